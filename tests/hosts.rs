//! Several hosts for real: network namespaces as a learner host, two actor hosts and an
//! evaluator host, each with its own address on a bridge (in a namespace of its own), joined by
//! veth pairs. Training runs over those addresses with TLS and the token while one actor's
//! link drops a tenth of its packets (iptables' statistic match; this kernel has no netem) and
//! the other's is cut for 20 s. Checked: training finishes, the cut actor is noticed and
//! rejoins, no segment is counted twice, and the evaluator on its own host follows the
//! learner. Needs root (namespaces); prints SKIPPED with the reason otherwise. Everything it
//! made is removed at the end, also when an assertion fails.

mod common;

use common::Proc;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn ptn() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ptn"))
}

fn sh(program: &str, args: &[&str]) -> Output {
    Command::new(program)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{program} {args:?}: {e}"))
}

fn must(program: &str, args: &[&str]) {
    let output = sh(program, args);
    assert!(
        output.status.success(),
        "{program} {args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// Why namespaces cannot be made here, if they cannot.
fn cannot_make_hosts() -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("network namespaces need root".into());
    }
    for tool in ["ip", "iptables", "curl"] {
        if sh("sh", &["-c", &format!("command -v {tool}")])
            .stdout
            .is_empty()
        {
            return Some(format!("{tool} is not installed"));
        }
    }
    None
}

/// The namespaces and links of one test; removed on drop.
struct Hosts {
    prefix: String,
    names: Vec<String>,
}

/// The hosts: name suffix and address on the bridge.
const HOSTS: [(&str, &str); 4] = [
    ("learner", "10.77.0.1"),
    ("actor1", "10.77.0.2"),
    ("actor2", "10.77.0.3"),
    ("evaluator", "10.77.0.4"),
];

impl Hosts {
    fn make() -> Hosts {
        let prefix = format!("ptn{}", std::process::id() % 100_000);
        let switch = format!("{prefix}-sw");
        let mut hosts = Hosts {
            prefix: prefix.clone(),
            names: vec![switch.clone()],
        };
        must("ip", &["netns", "add", &switch]);
        must(
            "ip",
            &["-n", &switch, "link", "add", "br0", "type", "bridge"],
        );
        must("ip", &["-n", &switch, "link", "set", "br0", "up"]);
        for (i, (host, addr)) in HOSTS.iter().enumerate() {
            let ns = format!("{prefix}-{host}");
            must("ip", &["netns", "add", &ns]);
            hosts.names.push(ns.clone());
            let (inside, outside) = (format!("{prefix}h{i}"), format!("{prefix}s{i}"));
            must(
                "ip",
                &[
                    "link", "add", &inside, "type", "veth", "peer", "name", &outside,
                ],
            );
            must(
                "ip",
                &["link", "set", &inside, "netns", &ns, "name", "eth0"],
            );
            must("ip", &["link", "set", &outside, "netns", &switch]);
            must(
                "ip",
                &[
                    "-n", &switch, "link", "set", &outside, "master", "br0", "up",
                ],
            );
            must(
                "ip",
                &[
                    "-n",
                    &ns,
                    "addr",
                    "add",
                    &format!("{addr}/24"),
                    "dev",
                    "eth0",
                ],
            );
            must("ip", &["-n", &ns, "link", "set", "eth0", "up"]);
            must("ip", &["-n", &ns, "link", "set", "lo", "up"]);
        }
        hosts
    }

    fn ns(&self, host: &str) -> String {
        format!("{}-{host}", self.prefix)
    }

    /// `ptn args…` on `host`.
    fn ptn(&self, host: &str, args: &[&str]) -> Command {
        let mut command = Command::new("ip");
        command
            .args(["netns", "exec", &self.ns(host)])
            .arg(ptn())
            .args(args);
        command
    }

    /// Runs `program args…` on `host` to its end.
    fn run(&self, host: &str, program: &str, args: &[&str]) -> Output {
        let ns = self.ns(host);
        let mut all = vec!["netns", "exec", &ns, program];
        all.extend(args);
        sh("ip", &all)
    }

    /// One counter of the learner's metrics page (served on its host's loopback).
    fn learner_metric(&self, name: &str) -> Option<f64> {
        let page = self.run(
            "learner",
            "curl",
            &["-s", "--max-time", "3", "http://127.0.0.1:9100/metrics"],
        );
        String::from_utf8_lossy(&page.stdout)
            .lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for name in self.names.iter().rev() {
            // Ends whatever still runs there, then removes the namespace (and its links).
            sh("ip", &["netns", "pids", name])
                .stdout
                .split(|b| *b == b'\n')
                .for_each(|pid| {
                    if let Ok(pid) = String::from_utf8_lossy(pid).trim().parse::<i32>() {
                        // SAFETY: a process in a namespace this test made.
                        unsafe { libc::kill(pid, libc::SIGKILL) };
                    }
                });
            let _ = sh("ip", &["netns", "del", name]);
        }
    }
}

fn spawn(command: &mut Command, log: &Path) -> Proc {
    let file = std::fs::File::create(log).unwrap();
    Proc(
        command
            .stdout(file.try_clone().unwrap())
            .stderr(file)
            .spawn()
            .unwrap(),
    )
}

fn wait_for(what: &str, seconds: u64, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    while !done() {
        assert!(
            Instant::now() < deadline,
            "timed out after {seconds} s waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn training_across_hosts_survives_a_lossy_link_and_a_cut_one_over_tls() {
    if let Some(reason) = cannot_make_hosts() {
        println!("SKIPPED multi-host test: {reason}");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    must(
        "bash",
        &[
            common::repo_root()
                .join("deploy/certs.sh")
                .to_str()
                .unwrap(),
            "--out",
            certs.to_str().unwrap(),
            "--ip",
            "10.77.0.1",
            "--ip",
            "10.77.0.4",
        ],
    );
    let token = dir.path().join("token");
    std::fs::write(&token, "across-hosts\n").unwrap();
    let (ca, cert, key) = (
        certs.join("ca.pem"),
        certs.join("server.pem"),
        certs.join("server.key"),
    );
    let path = |p: &Path| p.to_str().unwrap().to_owned();
    let hosts = Hosts::make();

    // Every host reaches the learner's host: a closed port there refuses the connection
    // (curl's exit code 7) instead of timing out (28).
    for host in ["actor1", "actor2", "evaluator"] {
        let probe = hosts.run(
            host,
            "curl",
            &["-s", "--max-time", "3", "http://10.77.0.1:9/"],
        );
        assert_eq!(
            probe.status.code(),
            Some(7),
            "{host} cannot reach the learner host"
        );
    }

    let run_dir = dir.path().join("run");
    let mut learner = spawn(
        &mut hosts.ptn(
            "learner",
            &[
                "train",
                "--env",
                "InvertedPendulum-v4",
                "--algo",
                "ppo",
                // 640 iterations: long enough that the run outlasts the cut and the rejoin
                // (about 25 s) on a fast machine (160 did not, once the update got faster).
                "--steps",
                "1310720",
                "--set",
                "num_envs=2",
                "--set",
                "eval_every=0",
                "--mode",
                "async",
                "--listen",
                "10.77.0.1:50051",
                "--metrics-listen",
                "127.0.0.1:9100",
                "--tls-cert",
                &path(&cert),
                "--tls-key",
                &path(&key),
                "--token-file",
                &path(&token),
                "--run-dir",
                &path(&run_dir),
            ],
        ),
        &dir.path().join("learner.log"),
    );
    let actor_args = [
        "actor",
        "--learner",
        "https://10.77.0.1:50051",
        "--tls-ca",
        &path(&ca),
        "--token-file",
        &path(&token),
    ];
    let mut actor1 = spawn(
        &mut hosts.ptn("actor1", &actor_args),
        &dir.path().join("actor1.log"),
    );
    let mut actor2 = spawn(
        &mut hosts.ptn("actor2", &actor_args),
        &dir.path().join("actor2.log"),
    );
    let _evaluator = spawn(
        &mut hosts.ptn(
            "evaluator",
            &[
                "evaluator",
                "--learner",
                "https://10.77.0.1:50051",
                "--tls-ca",
                &path(&ca),
                "--listen",
                "10.77.0.4:50052",
                "--tls-cert",
                &path(&cert),
                "--tls-key",
                &path(&key),
                "--token-file",
                &path(&token),
            ],
        ),
        &dir.path().join("evaluator.log"),
    );
    wait_for("two actors training", 90, || {
        hosts.learner_metric("ptn_learner_actors_connected") == Some(2.0)
            && hosts
                .learner_metric("ptn_learner_weights_version")
                .unwrap_or(0.0)
                >= 2.0
    });

    // A tenth of actor 1's packets dropped, both ways, for the rest of the run.
    for chain in ["INPUT", "OUTPUT"] {
        let rule = hosts.run(
            "actor1",
            "iptables",
            &[
                "-A",
                chain,
                "-m",
                "statistic",
                "--mode",
                "random",
                "--probability",
                "0.1",
                "-j",
                "DROP",
            ],
        );
        assert!(
            rule.status.success(),
            "iptables: {}",
            String::from_utf8_lossy(&rule.stderr)
        );
    }
    // Actor 2's link cut for 20 s: the learner drops it within its 10 s lease (and 15 s).
    let cut = Instant::now();
    let down = hosts.run("actor2", "ip", &["link", "set", "eth0", "down"]);
    assert!(down.status.success());
    wait_for("the cut actor to be dropped", 15, || {
        hosts.learner_metric("ptn_learner_actors_connected") == Some(1.0)
    });
    println!("the cut actor was dropped after {:?}", cut.elapsed());
    std::thread::sleep(Duration::from_secs(20).saturating_sub(cut.elapsed()));
    assert!(
        hosts
            .run("actor2", "ip", &["link", "set", "eth0", "up"])
            .status
            .success()
    );
    wait_for("the cut actor to rejoin", 60, || {
        hosts.learner_metric("ptn_learner_actors_connected") == Some(2.0)
    });

    // The evaluator on its own host follows the learner's versions.
    let eval_status = || {
        let output = hosts.run(
            "evaluator",
            ptn().to_str().unwrap(),
            &[
                "eval",
                "--addr",
                "https://10.77.0.4:50052",
                "--tls-ca",
                &path(&ca),
                "--token-file",
                &path(&token),
                "status",
            ],
        );
        String::from_utf8_lossy(&output.stdout).into_owned()
    };
    let version_of = |status: &str| -> f64 {
        status
            .lines()
            .find_map(|l| {
                l.trim()
                    .strip_prefix("weights version")?
                    .trim_start_matches([':', ' '])
                    .split_whitespace()
                    .next()?
                    .parse()
                    .ok()
            })
            .unwrap_or(0.0)
    };
    wait_for("the evaluator to follow", 60, || {
        let learner = hosts
            .learner_metric("ptn_learner_weights_version")
            .unwrap_or(0.0);
        learner > 0.0 && version_of(&eval_status()) >= learner - 2.0
    });

    let status = common::exit_within(&mut learner.0, 600, || "the learner's run".into());
    let log = std::fs::read_to_string(dir.path().join("learner.log")).unwrap();
    assert!(status.success(), "the learner failed:\n{log}");
    let field = |name| common::closing_count(&log, name);
    // 640 iterations of two 1024-step segments: each learned from once.
    assert_eq!(field("accepted"), 1280);
    assert_eq!((field("rejected"), field("replayed")), (0, 0));
    println!(
        "accepted {}, dropped as stale {}, lost {}",
        field("accepted"),
        field("dropped_stale"),
        field("lost")
    );
    for (name, actor) in [("actor1", &mut actor1), ("actor2", &mut actor2)] {
        let actor_log = || std::fs::read_to_string(dir.path().join(format!("{name}.log"))).unwrap();
        let exited = common::exit_within(&mut actor.0, 20, || {
            format!(
                "{name} after the run finished:\n{}\nlearner:\n{log}",
                actor_log()
            )
        });
        assert!(exited.success(), "{name} exited {exited}:\n{}", actor_log());
    }
}
