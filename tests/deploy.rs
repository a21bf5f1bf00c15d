//! The containers for real: the image built from the local debootstrap base, `compose up`
//! with two actors, weights versions advancing, the evaluator queried over gRPC from outside
//! the containers, an actor container killed and one added, `compose down -v` leaving
//! nothing; and the same services as a stack on a single-node Swarm.
//!
//! Where no Docker engine answers, each test says it is skipped and why, and passes.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

const IMAGE: &str = "ptn:e2e";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

fn run(program: &str, args: &[&str], dir: &Path, env: &[(&str, String)]) -> Output {
    Command::new(program)
        .args(args)
        .current_dir(dir)
        .envs(env.iter().map(|(k, v)| (k, v.as_str())))
        .output()
        .unwrap_or_else(|e| panic!("running {program}: {e}"))
}

fn ok(program: &str, args: &[&str], dir: &Path, env: &[(&str, String)]) -> String {
    let out = run(program, args, dir, env);
    assert!(
        out.status.success(),
        "{program} {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// None when a Docker engine answers; else why the tests cannot run here.
fn no_docker() -> Option<String> {
    match Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output()
    {
        Err(e) => Some(format!("no docker command ({e})")),
        Ok(out) if !out.status.success() => Some(format!(
            "no Docker engine answers: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        )),
        Ok(_) => None,
    }
}

/// Builds the image once per test binary (base from debootstrap, then deploy/image.sh), and
/// runs one deployment at a time: two stacks at once would only starve each other.
fn image() -> std::sync::MutexGuard<'static, ()> {
    static BUILT: OnceLock<()> = OnceLock::new();
    static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());
    let guard = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    BUILT.get_or_init(|| {
        let root = repo();
        ok("deploy/base-image.sh", &["ptn-base:bookworm"], &root, &[]);
        let log = ok(
            "deploy/image.sh",
            &[
                "--base",
                "ptn-base:bookworm",
                "--tag",
                IMAGE,
                "--binary",
                env!("CARGO_BIN_EXE_ptn"),
            ],
            &root,
            &[],
        );
        eprintln!("{log}");
    });
    guard
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The counters a service serves on /metrics, or None while it does not answer.
fn metrics(port: u16) -> Option<Vec<(String, f64)>> {
    let mut stream = TcpStream::connect(("127.0.0.1", port)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    stream
        .write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .ok()?;
    let mut reply = String::new();
    stream.read_to_string(&mut reply).ok()?;
    let (head, body) = reply.split_once("\r\n\r\n")?;
    if !head.starts_with("HTTP/1.1 200") {
        return None;
    }
    Some(
        body.lines()
            .filter(|l| !l.starts_with('#'))
            .filter_map(|l| {
                let (name, value) = l.split_once(' ')?;
                Some((name.to_owned(), value.parse().ok()?))
            })
            .collect(),
    )
}

fn metric(port: u16, name: &str) -> Option<f64> {
    metrics(port)?
        .into_iter()
        .find(|(n, _)| n == name)
        .map(|(_, v)| v)
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(
            start.elapsed() < limit,
            "timed out after {limit:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    eprintln!("{what}: after {:.1} s", start.elapsed().as_secs_f64());
}

fn version(port: u16) -> f64 {
    metric(port, "ptn_learner_weights_version").unwrap_or(-1.0)
}

/// `docker-compose` (v1) where installed, else the `docker compose` plugin.
fn compose_command() -> (String, Vec<String>) {
    let v1 = Command::new("docker-compose").arg("version").output();
    if v1.is_ok_and(|o| o.status.success()) {
        ("docker-compose".into(), vec![])
    } else {
        ("docker".into(), vec!["compose".into()])
    }
}

struct Compose {
    program: String,
    prefix: Vec<String>,
    env: Vec<(&'static str, String)>,
    dir: PathBuf,
    project: String,
}

impl Compose {
    fn run(&self, args: &[&str]) -> String {
        let mut all: Vec<&str> = self.prefix.iter().map(String::as_str).collect();
        all.extend(args);
        ok(&self.program, &all, &self.dir, &self.env)
    }

    fn containers(&self, service: &str, all: bool) -> Vec<String> {
        let project = format!("label=com.docker.compose.project={}", self.project);
        let service = format!("label=com.docker.compose.service={service}");
        let mut args = vec!["ps", "-q", "--filter", &project, "--filter", &service];
        if all {
            args.push("-a");
        }
        ok("docker", &args, &self.dir, &[])
            .lines()
            .map(str::to_owned)
            .collect()
    }
}

impl Drop for Compose {
    fn drop(&mut self) {
        // Also after a failed assertion: leave nothing running.
        let mut all: Vec<&str> = self.prefix.iter().map(String::as_str).collect();
        all.extend(["down", "-v", "--remove-orphans", "--timeout", "20"]);
        let _ = run(&self.program, &all, &self.dir, &self.env);
    }
}

/// `ptn eval` against the deployment's evaluator, over TLS with the deployment's token.
fn ptn_eval(addr: &str, args: &[&str]) -> String {
    let mut all = vec![
        "eval",
        "--addr",
        addr,
        "--tls-ca",
        "deploy/secrets/ca.pem",
        "--token-file",
        "deploy/secrets/ptn_token",
    ];
    all.extend(args);
    ok(env!("CARGO_BIN_EXE_ptn"), &all, &repo(), &[])
}

#[test]
fn compose_trains_serves_queries_survives_an_actor_loss_and_scales() {
    if let Some(reason) = no_docker() {
        eprintln!("SKIPPED compose end-to-end test: {reason}");
        return;
    }
    let _image = image();
    let (program, prefix) = compose_command();
    let (evaluator_port, learner_metrics) = (free_port(), free_port());
    let project = format!("ptne2e{}", std::process::id());
    let compose = Compose {
        program,
        prefix,
        env: vec![
            ("COMPOSE_PROJECT_NAME", project.clone()),
            ("PTN_IMAGE", IMAGE.into()),
            ("PTN_EVALUATOR_PORT", evaluator_port.to_string()),
            ("PTN_LEARNER_METRICS_PORT", learner_metrics.to_string()),
            ("PTN_EVALUATOR_METRICS_PORT", free_port().to_string()),
        ],
        dir: repo().join("deploy"),
        project,
    };
    compose.run(&["up", "-d", "--scale", "actor=2"]);
    assert_eq!(compose.containers("actor", false).len(), 2);

    wait_for("3 weights versions", Duration::from_secs(300), || {
        version(learner_metrics) >= 3.0
    });
    assert_eq!(
        metric(learner_metrics, "ptn_learner_actors_connected"),
        Some(2.0)
    );
    assert_eq!(
        metric(learner_metrics, "ptn_learner_segments_rejected_total"),
        Some(0.0)
    );

    // Queries from outside the containers, through the published port.
    let addr = format!("https://127.0.0.1:{evaluator_port}");
    wait_for("the evaluator's health", Duration::from_secs(120), || {
        run(
            env!("CARGO_BIN_EXE_ptn"),
            &[
                "health",
                "--addr",
                &addr,
                "--tls-ca",
                "deploy/secrets/ca.pem",
            ],
            &repo(),
            &[],
        )
        .status
        .success()
    });
    let status = ptn_eval(&addr, &["status"]);
    let anonymous = run(
        env!("CARGO_BIN_EXE_ptn"),
        &[
            "eval",
            "--addr",
            &addr,
            "--tls-ca",
            "deploy/secrets/ca.pem",
            "status",
        ],
        &repo(),
        &[],
    );
    let stderr = String::from_utf8_lossy(&anonymous.stderr);
    assert!(
        !anonymous.status.success() && stderr.contains("--token-file"),
        "a query without the token is refused: {stderr}"
    );
    assert!(status.contains("Hopper-v4"), "{status}");
    let obs = ["0.1"; 11].join(",");
    let acted = ptn_eval(&addr, &["act", "--obs", &obs, "--policy", "tree"]);
    let numbers: Vec<f64> = acted
        .split(|c: char| c.is_whitespace() || c == ',' || c == '[' || c == ']')
        .filter_map(|t| t.parse().ok())
        .collect();
    assert!(numbers.len() >= 3, "three action components: {acted}");
    let evaluated = ptn_eval(
        &addr,
        &[
            "evaluate",
            "--task",
            "Hopper-v4",
            "--episodes",
            "2",
            "--policy",
            "tree",
        ],
    );
    assert!(evaluated.contains("mean"), "{evaluated}");

    // One actor killed: the learner goes on.
    let victim = compose.containers("actor", false)[0].clone();
    ok("docker", &["kill", &victim], &repo(), &[]);
    let at_kill = version(learner_metrics);
    wait_for(
        "2 more versions after an actor was killed",
        Duration::from_secs(300),
        || version(learner_metrics) >= at_kill + 2.0,
    );

    // A third actor joins.
    compose.run(&["up", "-d", "--no-recreate", "--scale", "actor=3"]);
    wait_for("3 actors connected", Duration::from_secs(120), || {
        metric(learner_metrics, "ptn_learner_actors_connected") == Some(3.0)
    });
    // The count can reach 3 before the new actor registers (the killed actor's lease outlives
    // it by up to 10 s while its restart registers again): wait for the new actor's own log.
    let joined = ok(
        "docker",
        &[
            "ps",
            "-q",
            "--filter",
            "label=com.docker.compose.container-number=3",
            "--filter",
            &format!("label=com.docker.compose.project={}", compose.project),
        ],
        &repo(),
        &[],
    );
    let third = joined.lines().next().expect("a third actor container");
    wait_for(
        "the third actor registered",
        Duration::from_secs(120),
        || {
            let logs = run("docker", &["logs", third], &repo(), &[]);
            String::from_utf8_lossy(&logs.stderr).contains("registered")
                || String::from_utf8_lossy(&logs.stdout).contains("registered")
        },
    );
    let before = version(learner_metrics);
    wait_for(
        "training going on with 3 actors",
        Duration::from_secs(300),
        || version(learner_metrics) > before,
    );

    compose.run(&["down", "-v", "--remove-orphans", "--timeout", "30"]);
    let label = format!("label=com.docker.compose.project={}", compose.project);
    for kind in [
        vec!["ps", "-a", "-q", "--filter", &label],
        vec!["volume", "ls", "-q", "--filter", &label],
        vec!["network", "ls", "-q", "--filter", &label],
    ] {
        let left = ok("docker", &kind, &repo(), &[]);
        assert!(
            left.trim().is_empty(),
            "docker {kind:?} still lists: {left}"
        );
    }
}

#[test]
fn the_stack_runs_on_a_single_node_swarm() {
    if let Some(reason) = no_docker() {
        eprintln!("SKIPPED swarm test: {reason}");
        return;
    }
    let _image = image();
    let root = repo();
    let state = ok(
        "docker",
        &["info", "--format", "{{.Swarm.LocalNodeState}}"],
        &root,
        &[],
    );
    let made_swarm = state.trim() == "inactive";
    if made_swarm {
        ok(
            "docker",
            &["swarm", "init", "--advertise-addr", "127.0.0.1"],
            &root,
            &[],
        );
    }
    struct Swarm {
        stack: String,
        leave: bool,
    }
    impl Drop for Swarm {
        fn drop(&mut self) {
            let _ = Command::new("docker")
                .args(["stack", "rm", &self.stack])
                .output();
            let label = format!("label=com.docker.stack.namespace={}", self.stack);
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(60) {
                let left = Command::new("docker")
                    .args(["ps", "-a", "-q", "--filter", &label])
                    .output();
                if left.is_ok_and(|o| o.stdout.is_empty()) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(500));
            }
            // Swarm keeps a stack's volumes; the test's run folder goes with it.
            if let Ok(out) = Command::new("docker")
                .args(["volume", "ls", "-q", "--filter", &label])
                .output()
            {
                for volume in String::from_utf8_lossy(&out.stdout).lines() {
                    let _ = Command::new("docker")
                        .args(["volume", "rm", volume])
                        .output();
                }
            }
            if self.leave {
                let _ = Command::new("docker")
                    .args(["swarm", "leave", "--force"])
                    .output();
            }
        }
    }
    let stack = format!("ptnswarm{}", std::process::id());
    let swarm = Swarm {
        stack: stack.clone(),
        leave: made_swarm,
    };
    let node = ok(
        "docker",
        &["node", "ls", "-q", "--filter", "role=manager"],
        &root,
        &[],
    );
    let node = node.lines().next().expect("a manager node").to_owned();
    ok(
        "docker",
        &["node", "update", "--label-add", "ptn.learner=true", &node],
        &root,
        &[],
    );
    let learner_metrics = free_port();
    let env = [
        ("PTN_IMAGE", IMAGE.to_owned()),
        ("PTN_ACTORS", "2".to_owned()),
        ("PTN_LEARNER_METRICS_PORT", learner_metrics.to_string()),
        ("PTN_EVALUATOR_PORT", free_port().to_string()),
    ];
    ok(
        "docker",
        &["stack", "deploy", "-c", "stack.yaml", &stack],
        &root.join("deploy"),
        &env,
    );

    let replicas = |service: &str| {
        let name = format!("name={stack}_{service}");
        ok(
            "docker",
            &[
                "service",
                "ls",
                "--filter",
                &name,
                "--format",
                "{{.Replicas}}",
            ],
            &root,
            &[],
        )
        .trim()
        .to_owned()
    };
    wait_for(
        "2/2 actor replicas and the learner running",
        Duration::from_secs(180),
        || {
            replicas("actor") == "2/2"
                && replicas("learner") == "1/1"
                && replicas("evaluator") == "1/1"
        },
    );
    // Training may advance on the first actor's segments before the second has registered
    // (a replica counts as running before it has reached the learner): both must join.
    wait_for(
        "training advancing on the swarm (2 versions) with both actors connected",
        Duration::from_secs(300),
        || {
            version(learner_metrics) >= 2.0
                && metric(learner_metrics, "ptn_learner_actors_connected") == Some(2.0)
        },
    );
    drop(swarm);
    let label = format!("label=com.docker.stack.namespace={stack}");
    let left = ok(
        "docker",
        &["ps", "-a", "-q", "--filter", &label],
        &root,
        &[],
    );
    assert!(left.trim().is_empty(), "stack containers left: {left}");
}
