//! The distributed trainer for real: a learner (`ptn train --listen`) and actor processes
//! (`ptn actor`) over gRPC on loopback — reproduction of the single-process run, training with
//! several actors, an actor killed with SIGKILL and restarted, a learner killed and resumed,
//! every kind of bad segment refused and counted, and the shared token.

mod common;

use common::Proc;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ptn_proto::learner_client::LearnerClient;
use ptn_proto::{
    HeartbeatRequest, LearnerStatusRequest, LearnerStatusResponse, Matrix, Protocol,
    RegisterRequest, RegisterResponse, Segment, Stats,
};
use tonic::Code;
use tonic::transport::Channel;

const V1: i32 = Protocol::V1 as i32;

fn ptn() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ptn"))
}

/// Starts a learner on a free loopback port; returns it and its URL.
#[allow(clippy::zombie_processes)] // the child is killed and waited for when its Proc drops
fn learner(args: &[&str], env: &[(&str, &str)]) -> (Proc, String) {
    let mut command = ptn();
    command
        .args([
            "train",
            "--listen",
            "127.0.0.1:0",
            "--env",
            "InvertedPendulum-v4",
        ])
        .args(args);
    for (k, v) in env {
        command.env(k, v);
    }
    let mut child = command
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut reader = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    loop {
        line.clear();
        assert!(
            reader.read_line(&mut line).unwrap() > 0,
            "learner exited before listening"
        );
        if let Some(addr) = line.trim().strip_prefix("learner listening on ") {
            let url = format!("http://{addr}");
            // Keep draining the learner's stderr so it never blocks on a full pipe.
            std::thread::spawn(move || for _ in reader.lines() {});
            return (Proc(child), url);
        }
    }
}

/// A learner of `steps` steps (more flags in `extra`) whose run folder is `dir`/run.
fn learner_in(dir: &Path, steps: &str, extra: &[&str], env: &[(&str, &str)]) -> (Proc, String) {
    let run = dir.join("run");
    let args = ["--steps", steps, "--run-dir", run.to_str().unwrap()];
    learner(&[&args[..], extra].concat(), env)
}

fn actor(url: &str, envs: u32, env: &[(&str, &str)]) -> Proc {
    actor_on(url, envs, env, "grpc")
}

fn actor_on(url: &str, envs: u32, env: &[(&str, &str)], transport: &str) -> Proc {
    actor_logging(url, envs, env, transport, Stdio::null())
}

/// An actor whose log (stderr) goes to `log`.
fn actor_logging(
    url: &str,
    envs: u32,
    env: &[(&str, &str)],
    transport: &str,
    log: impl Into<Stdio>,
) -> Proc {
    let mut command = ptn();
    command.args([
        "actor",
        "--learner",
        url,
        "--num-envs",
        &envs.to_string(),
        "--transport",
        transport,
    ]);
    for (k, v) in env {
        command.env(k, v);
    }
    Proc(command.stdout(Stdio::null()).stderr(log).spawn().unwrap())
}

/// `ptn evaluator` following the learner at `url` with `token`.
fn evaluator_following(url: &str, token: &str) -> Command {
    let mut command = ptn();
    command
        .args(["evaluator", "--listen", "127.0.0.1:0", "--learner", url])
        .env("PTN_TOKEN", token);
    command
}

async fn client(url: &str) -> LearnerClient<Channel> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match Channel::from_shared(url.to_owned())
            .unwrap()
            .connect()
            .await
        {
            Ok(channel) => return LearnerClient::new(channel),
            Err(err) => assert!(Instant::now() < deadline, "cannot reach {url}: {err}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn status(client: &mut LearnerClient<Channel>) -> LearnerStatusResponse {
    client
        .status(LearnerStatusRequest { protocol: V1 })
        .await
        .unwrap()
        .into_inner()
}

/// Polls the learner until `done` holds, failing after `seconds`.
async fn wait_for(
    client: &mut LearnerClient<Channel>,
    seconds: u64,
    what: &str,
    done: impl Fn(&LearnerStatusResponse) -> bool,
) -> LearnerStatusResponse {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    loop {
        let s = status(client).await;
        if done(&s) {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}: {s:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn wait_exit(proc: &mut Proc, seconds: u64) -> std::process::ExitStatus {
    common::exit_within(&mut proc.0, seconds, || {
        "a process that should have finished".into()
    })
}

fn rows(dir: &Path, file: &str) -> Vec<String> {
    std::fs::read_to_string(dir.join(file))
        .unwrap()
        .lines()
        .skip(1)
        .map(str::to_owned)
        .collect()
}

/// The iteration column of a run's progress.csv.
fn iterations(run: &Path) -> Vec<u64> {
    rows(run, "progress.csv")
        .iter()
        .map(|r| r.split(',').next().unwrap().parse().unwrap())
        .collect()
}

#[test]
fn one_actor_in_sync_mode_reproduces_the_single_process_trainer_over_shm() {
    reproduces_the_single_process_trainer("shm");
}

#[test]
fn one_actor_in_sync_mode_reproduces_the_single_process_trainer_over_grpc() {
    reproduces_the_single_process_trainer("grpc");
}

fn reproduces_the_single_process_trainer(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (single, distributed) = (dir.path().join("single"), dir.path().join("distributed"));
    let settings = [
        "--env",
        "InvertedPendulum-v4",
        "--algo",
        "ptn",
        "--seed",
        "3",
        "--steps",
        "10240",
        "--set",
        "eval_every=0",
    ];
    common::succeed(
        ptn()
            .args(["train", "--run-dir"])
            .arg(&single)
            .args(settings),
    );
    common::succeed(
        ptn()
            .args([
                "train",
                "--actors",
                "1",
                "--transport",
                transport,
                "--run-dir",
            ])
            .arg(&distributed)
            .args(settings),
    );

    // Same counters, same episodes (steps, lengths), returns within float tolerance.
    let counters = |dir: &Path| -> Vec<String> {
        rows(dir, "progress.csv")
            .iter()
            .map(|r| r.split(',').take(2).collect::<Vec<_>>().join(","))
            .collect()
    };
    assert_eq!(counters(&single), counters(&distributed));
    let (a, b) = (
        rows(&single, "episodes.csv"),
        rows(&distributed, "episodes.csv"),
    );
    assert_eq!(a.len(), b.len(), "same number of episodes");
    assert!(a.len() > 50);
    for (x, y) in a.iter().zip(&b) {
        let (x, y): (Vec<&str>, Vec<&str>) = (x.split(',').collect(), y.split(',').collect());
        assert_eq!((x[0], x[3]), (y[0], y[3]), "episode step and length");
        let (rx, ry): (f64, f64) = (x[2].parse().unwrap(), y[2].parse().unwrap());
        assert!(
            (rx - ry).abs() <= 1e-6 * (1.0 + rx.abs()),
            "returns {rx} and {ry}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actors_train_over_grpc_survive_a_kill_and_rejoin() {
    survive_a_kill_and_rejoin("grpc", &["--sync-wait-ms", "300"]).await;
}

/// Over shared memory the killed actor's iceoryx2 node is left behind; the restarted actor's
/// new node cleans it up and joins the same services.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actors_train_over_shm_survive_a_kill_and_rejoin() {
    survive_a_kill_and_rejoin("shm", &["--sync-wait-ms", "300"]).await;
}

/// In asynchronous mode the survivor of two actors learns, from waiting in vain, that it has
/// to supply the whole iteration.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn async_actors_survive_a_kill_and_rejoin() {
    survive_a_kill_and_rejoin("shm", &["--mode", "async"]).await;
}

/// The run is far longer than the test: on a fast machine a short one could end before the
/// restarted actor is seen, so the test stops the learner with SIGTERM once it has.
async fn survive_a_kill_and_rejoin(transport: &str, mode: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args = vec![
        "--algo",
        "ptn",
        "--steps",
        "10240000",
        "--set",
        "num_envs=2",
        "--set",
        "steps_per_iteration=512",
        "--set",
        "eval_every=0",
        "--run-dir",
        run.to_str().unwrap(),
    ];
    args.extend(mode);
    let (mut learner, url) = learner(&args, &[]);
    let mut client = client(&url).await;
    let first = actor_on(&url, 1, &[], transport);
    let _second = actor_on(&url, 1, &[], transport);
    let s = wait_for(&mut client, 60, "three versions from two actors", |s| {
        s.weights_version >= 3 && s.segments_accepted >= 6
    })
    .await;
    if transport == "grpc" {
        assert_eq!(s.actors_connected, 2, "{s:?}");
    }

    // SIGKILL one actor: the learner goes on with the other.
    let mut killed = first;
    killed.0.kill().unwrap();
    killed.0.wait().unwrap();
    let before = status(&mut client).await.weights_version;
    wait_for(&mut client, 60, "progress with one actor left", |s| {
        s.weights_version >= before + 2
    })
    .await;

    // A restarted actor joins again.
    let _restarted = actor_on(&url, 1, &[], transport);
    let before = status(&mut client).await.weights_version;
    let seen = wait_for(&mut client, 60, "progress with the restarted actor", |s| {
        s.weights_version >= before + 2 && (transport == "shm" || s.actors_connected == 2)
    })
    .await
    .weights_version;

    common::send_signal(learner.0.id(), "TERM");
    assert!(
        wait_exit(&mut learner, 60).success(),
        "SIGTERM is a clean stop"
    );
    let iterations = iterations(&run);
    assert!(
        iterations.len() as u64 >= seen,
        "{iterations:?}, {seen} seen"
    );
    assert!(
        iterations.iter().copied().eq(1..=iterations.len() as u64),
        "every iteration logged once: {iterations:?}"
    );
}

/// An asynchronous learner of `algo` with the paper's n, far from its last step, for actors to
/// join.
fn async_learner(algo: &str, num_envs: usize, run: &Path) -> (Proc, String) {
    let num_envs = format!("num_envs={num_envs}");
    learner(
        &[
            "--algo",
            algo,
            // Far more than a test trains: a quick host finishes 204 800 PPO steps inside
            // the minute a lease test takes, and the learner then exits under it.
            "--steps",
            "20480000",
            "--set",
            &num_envs,
            "--set",
            "eval_every=0",
            "--mode",
            "async",
            "--run-dir",
            run.to_str().unwrap(),
        ],
        &[],
    )
}

/// Asynchronous actors faster than the learner pace themselves instead of filling every
/// queue on the way with segments that are too old by the time they are taken. With every
/// segment counted once (accepted = learned from), pacing leaves about one stale segment per
/// learned one here (31 per 34 on an idle 2-core machine, 89 per 34 under the full suite's
/// load, 187 per 34 beside two more trainings: a starved learner's versions come late, and
/// late versions are what the actors read as a dead peer). The bound allows for that. Without
/// pacing the actors outrun the learner without bound: each collects a 1 024-step segment in
/// tens of milliseconds, hundreds in the time the learner takes for sixteen versions. One
/// actor on each transport.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn async_actors_collect_about_what_the_learner_learns_from() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, url) = async_learner("ptn", 2, &dir.path().join("run"));
    let mut client = client(&url).await;
    let _grpc = actor_on(&url, 1, &[], "grpc");
    let _shm = actor_on(&url, 1, &[], "shm");
    let s = wait_for(&mut client, 120, "sixteen versions", |s| {
        s.weights_version >= 16
    })
    .await;
    assert!(
        s.segments_dropped_stale <= 6 * s.segments_accepted,
        "{} segments dropped as stale beside {} accepted: {s:?}",
        s.segments_dropped_stale,
        s.segments_accepted
    );
}

/// An asynchronous actor with a quarter of the run's environments (its peers never came, or
/// died) learns to supply four segments per version instead of waiting for versions that
/// only its own segments can bring.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_async_actor_alone_supplies_every_share_of_the_iteration() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, url) = async_learner("ppo", 4, &dir.path().join("run"));
    let mut client = client(&url).await;
    let _actor = actor(&url, 1, &[]);
    let s = wait_for(&mut client, 90, "ten versions from one actor", |s| {
        s.weights_version >= 10
    })
    .await;
    assert_eq!(s.segments_rejected, 0, "{s:?}");
}

/// One connection holds at most 256 calls open at once: the rest wait in the client's queue
/// instead of each taking a task and a copy of the weights on the learner.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_connection_opens_at_most_256_streams() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (_learner, url) = learner(
        &[
            "--algo",
            "ptn",
            "--steps",
            "100000",
            "--run-dir",
            run.to_str().unwrap(),
        ],
        &[],
    );
    let c = client(&url).await;
    // The indices of the calls the learner answered, in the order it answered them: the calls
    // still queued are not the first ones spawned but whichever lost the race.
    let answered = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let count = |answered: &std::sync::Mutex<Vec<usize>>| answered.lock().unwrap().len();
    let mut streams = Vec::new();
    for i in 0..300 {
        let (mut c, answered) = (c.clone(), answered.clone());
        streams.push(tokio::spawn(async move {
            let stream = c
                .watch_weights(ptn_proto::WatchWeightsRequest { protocol: V1 })
                .await
                .unwrap();
            answered.lock().unwrap().push(i);
            // Held open, never read.
            tokio::time::sleep(Duration::from_secs(3600)).await;
            drop(stream);
        }));
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while count(&answered) < 256 {
        assert!(Instant::now() < deadline, "fewer than 256 streams opened");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(count(&answered), 256);
    // Closing ten open streams lets as many queued calls through.
    let open: Vec<usize> = answered.lock().unwrap()[..10].to_vec();
    for i in open {
        streams[i].abort();
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while count(&answered) < 266 {
        assert!(Instant::now() < deadline, "closed streams freed no room");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert_eq!(
        count(&answered),
        266,
        "more calls went through than streams closed"
    );
    for stream in streams {
        stream.abort();
    }
}

/// The log of an actor of `args` that must stop on its own, failing, within 60 s.
fn log_of_a_failing_actor(args: &[&str]) -> String {
    let mut actor = Proc(
        ptn()
            .arg("actor")
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(!wait_exit(&mut actor, 60).success(), "the actor failed");
    let mut log = String::new();
    std::io::Read::read_to_string(&mut actor.0.stderr.take().unwrap(), &mut log).unwrap();
    log
}

/// Weights larger than the actor's `--max-message-mib` will be as large after any retry: the
/// actor stops with an error naming the flag, after one registration, instead of registering
/// again five times a second.
#[test]
fn an_actor_stops_when_the_weights_exceed_its_message_limit() {
    // 1024 hidden units make InvertedPendulum-v4's PTN weights 2.2 MB.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (_learner, url) = learner(
        &[
            "--algo",
            "ptn",
            "--steps",
            "100000",
            "--set",
            "hidden_dim=1024",
            "--run-dir",
            run.to_str().unwrap(),
        ],
        &[],
    );
    let log = log_of_a_failing_actor(&["--learner", &url, "--max-message-mib", "1"]);
    assert!(
        log.contains("raise --max-message-mib") && log.contains("the limit is: 1048576 bytes"),
        "{log}"
    );
    assert_eq!(log.matches("registered").count(), 1, "{log}");
}

/// A segment past the actor's own message limit will be as large after any retry: tonic's
/// client would reset the stream over it, which reads as a lost learner, and the actor
/// collected and lost a segment after every registration. It stops after the first
/// registration, before it collects.
#[test]
fn an_actor_stops_when_its_segments_exceed_its_message_limit() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, url) = learner_in(dir.path(), "100000", &[], &[]);
    // 40 environments × 2048 steps of InvertedPendulum-v4: 2.4 MB a segment.
    let log = log_of_a_failing_actor(&[
        "--learner",
        &url,
        "--num-envs",
        "40",
        "--max-message-mib",
        "1",
    ]);
    assert!(
        log.contains("past this actor's message limit of 1 MiB") && log.contains("--num-envs"),
        "{log}"
    );
    assert_eq!(log.matches("registered").count(), 1, "{log}");
}

/// Addresses and sizes that no retry could fix end the actor at once with a message naming
/// the flag, instead of a retry loop: an https:// address without the CA to check it, an actor
/// id the learner would refuse, and a token that would cross a network in clear text. A learner asked for more local actors than
/// shared memory takes says so before it starts any.
#[test]
fn an_actor_and_a_learner_refuse_addresses_and_sizes_that_cannot_work() {
    for (args, needle) in [
        (
            ["--learner", "127.0.0.1:50051"],
            "has no scheme; write http://127.0.0.1:50051",
        ),
        (["--learner", "https://127.0.0.1:50051"], "give --tls-ca"),
        (
            ["--learner", "ftp://127.0.0.1:50051"],
            "scheme 'ftp' is not http",
        ),
        (["--learner", "http://127.0.0.1"], "needs a host and a port"),
        (["--num-envs", "0"], "0 is not in 1..=4096"),
        (["--num-envs", "5000"], "5000 is not in 1..=4096"),
        (
            ["--max-message-mib", "0"],
            "'0' is not a size in MiB from 1 to 4096",
        ),
        // An id the learner would refuse at every registration.
        (
            ["--actor-id", &"a".repeat(200)],
            "--actor-id: actor_id is 200 bytes",
        ),
    ] {
        common::fail_saying(ptn().arg("actor").args(args), needle);
    }
    common::fail_saying(
        ptn()
            .args(["actor", "--learner", "http://10.255.0.1:50051"])
            .env("PTN_TOKEN", "secret"),
        "refusing to send the token in clear text",
    );
    // A learner refuses more local actors than shared memory takes, before it starts any.
    common::fail_saying(
        ptn().args([
            "train",
            "--actors",
            "65",
            "--set",
            "num_envs=65",
            "--set",
            "steps_per_iteration=2080",
        ]),
        "it takes at most 64 actors on one host",
    );
    // Nor does it start gRPC actors whose segments could not fit a message: they would be
    // refused at registration and restarted for ever.
    common::fail_saying(
        ptn().args([
            "train",
            "--env",
            "Humanoid-v4",
            "--actors",
            "1",
            "--transport",
            "grpc",
            "--set",
            "steps_per_iteration=65536",
        ]),
        "--actors 1: num_envs: segments of 1 environment × 65536 steps of Humanoid-v4",
    );
    // A token no client could send stops the learner and the evaluator before they serve
    // (its own local actors would be refused at every try, for ever).
    let long = "k".repeat(5000);
    for args in [
        &["train", "--actors", "1"][..],
        &["evaluator", "--weights", "never-read.safetensors"],
    ] {
        for (token, says) in [
            (
                "",
                "PTN_TOKEN is set but empty; unset it to run without a token",
            ),
            (" \t", "PTN_TOKEN holds no token (nothing but white space)"),
            ("abc\ndef", "PTN_TOKEN: the token's character 4 is '\\n'"),
            (&long, "PTN_TOKEN: the token is 5000 bytes, more than 4096"),
        ] {
            common::fail_saying(ptn().args(args).env("PTN_TOKEN", token), says);
        }
        // Nor does a token file that is not a file hang it or fill its memory.
        common::fail_saying(
            ptn().args(args).args(["--token-file", "/dev/zero"]),
            "token file: /dev/zero is not a regular file",
        );
    }
}

/// A learner that cannot serve (a TLS file missing, its metrics address taken) says so before
/// it makes its run folder, so the same command works once the cause is fixed.
#[test]
fn a_learner_that_cannot_serve_leaves_no_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let taken = taken.local_addr().unwrap().to_string();
    for (i, (args, says)) in [
        (
            &["--tls-cert", "missing.pem", "--tls-key", "missing.key"][..],
            "--tls-cert missing.pem: No such file",
        ),
        (&["--metrics-listen", &taken], "binding the metrics address"),
    ]
    .into_iter()
    .enumerate()
    {
        let run = dir.path().join(format!("run{i}"));
        common::fail_saying(
            ptn()
                .args(["train", "--listen", "127.0.0.1:0", "--run-dir"])
                .arg(&run)
                .args(args),
            says,
        );
        assert!(!run.exists(), "{args:?} left {}", run.display());
    }
}

/// `train --actors 2` starts its actors again: one killed with SIGKILL is reported and
/// replaced, and the run ends at full speed (were it not, every remaining synchronous
/// iteration would wait out the 30 s grace for the dead actor's share).
#[test]
fn train_restarts_a_killed_local_actor() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut child = ptn()
        .args(["train", "--actors", "2", "--env", "InvertedPendulum-v4"])
        .args(["--algo", "ptn", "--steps", "20480", "--set", "num_envs=2"])
        .args(["--set", "steps_per_iteration=512", "--set", "eval_every=0"])
        .arg("--run-dir")
        .arg(&run)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
            .collect::<Vec<_>>()
    });
    let mut learner = Proc(child);
    let deadline = Instant::now() + Duration::from_secs(120);
    let actors = loop {
        let logged = std::fs::read_to_string(run.join("progress.csv"))
            .map_or(0, |t| t.lines().count().saturating_sub(1));
        let actors = child_pids(learner.0.id());
        if logged >= 3 && actors.len() == 2 {
            break actors;
        }
        assert!(Instant::now() < deadline, "no progress from two actors");
        assert!(
            learner.0.try_wait().unwrap().is_none(),
            "the learner exited"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    common::send_signal(actors[0], "KILL");
    // 40 iterations: with one actor's share missing, each would wait out 30 s.
    assert!(wait_exit(&mut learner, 300).success(), "the run finishes");
    assert_eq!(
        rows(&run, "progress.csv").len(),
        40,
        "every iteration logged once"
    );
    let log = log.join().unwrap().join("\n");
    assert!(
        log.contains("exited (signal: 9") && log.contains("started again"),
        "{log}"
    );
}

/// The child processes of `pid` (of any of its threads).
fn child_pids(pid: u32) -> Vec<u32> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return vec![];
    };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("children")).ok())
        .flat_map(|c| {
            c.split_whitespace()
                .filter_map(|p| p.parse().ok())
                .collect::<Vec<u32>>()
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_learner_resumes_and_actors_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (mut learner_proc, url, port) = resumable_learner(&run, &[]);
    let _actor = actor(&url, 1, &[]);
    let mut c = client(&url).await;
    wait_for(&mut c, 60, "a few versions", |s| s.weights_version >= 4).await;
    learner_proc.0.kill().unwrap();
    learner_proc.0.wait().unwrap();

    // The same address again, resuming from the last checkpoint; the actor reconnects.
    finish_resumed(&port, &run, &[]);
}

/// A learner of 60 iterations of 512 steps, checkpointing each, into `run`, for the tests
/// that kill it; returns it, its URL and its port.
fn resumable_learner(run: &Path, extra: &[&str]) -> (Proc, String, String) {
    let args = [
        "--algo",
        "ptn",
        "--steps",
        "30720",
        "--set",
        "steps_per_iteration=512",
        "--set",
        "checkpoint_every=1",
        "--set",
        "eval_every=0",
        "--run-dir",
        run.to_str().unwrap(),
    ];
    let (learner, url) = learner(&[&args[..], extra].concat(), &[]);
    let port = url.rsplit(':').next().unwrap().to_owned();
    (learner, url, port)
}

/// Resumes the run at `run` on the killed learner's port and waits for it to finish all 60
/// iterations with the actors that reconnect, each logged once.
fn finish_resumed(port: &str, run: &Path, args: &[&str]) {
    let mut resumed = ptn();
    resumed
        .args([
            "train",
            "--listen",
            &format!("127.0.0.1:{port}"),
            "--resume",
            run.to_str().unwrap(),
        ])
        .args(args);
    let mut resumed = Proc(
        resumed
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    assert!(
        wait_exit(&mut resumed, 120).success(),
        "the resumed learner finishes the run with the reconnected actors"
    );
    let iterations = iterations(run);
    assert_eq!(
        iterations,
        (1..=60).collect::<Vec<_>>(),
        "one row per iteration, none repeated"
    );
}

/// A learner stopped (SIGSTOP) until its shared-memory actors' queues are full, then killed:
/// each actor is in a send that no subscriber will take, since the dead learner's subscriber
/// still counts as connected (until a new iceoryx2 node on the host cleans it up). The actors
/// give that send up once their heartbeats go unanswered and try to reconnect while no
/// learner is there; then they register with the resumed learner, and it finishes the run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shm_actors_blocked_by_a_killed_learners_full_queue_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // Segments of 64 steps (an iteration's 512 over its 8 environments), so that an actor
    // makes many in the stopped learner's 3 s.
    let quick = ["--sync-wait-ms", "50", "--set", "num_envs=8"];
    let (mut learner_proc, url, port) = resumable_learner(&run, &quick);
    let logs = [1, 2].map(|i| dir.path().join(format!("actor-{i}.log")));
    let _actors = logs
        .clone()
        .map(|log| actor_logging(&url, 1, &[], "shm", std::fs::File::create(log).unwrap()));
    let mut c = client(&url).await;
    wait_for(&mut c, 60, "a few versions", |s| s.weights_version >= 4).await;

    // Stopped, the learner takes nothing: an actor sends a segment of the old version every
    // 50 ms and the time to collect it, so its 8-segment queue is full well within the 3 s.
    let pid = learner_proc.0.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-STOP", &pid])
            .status()
            .unwrap()
            .success()
    );
    tokio::time::sleep(Duration::from_secs(3)).await;
    learner_proc.0.kill().unwrap();
    learner_proc.0.wait().unwrap();
    // Three missed heartbeats (1 s apart) end the session; the next connection fails.
    let before_kill = logs
        .clone()
        .map(|log| std::fs::read_to_string(log).unwrap().len());
    let deadline = Instant::now() + Duration::from_secs(30);
    for (log, from) in logs.iter().zip(before_kill) {
        while !std::fs::read_to_string(log).unwrap()[from..].contains("retrying in") {
            assert!(
                Instant::now() < deadline,
                "{} never tried to reconnect; its log:\n{}",
                log.display(),
                std::fs::read_to_string(log).unwrap()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    finish_resumed(&port, &run, &quick[..2]);
}

/// An actor beyond the shared-memory plane's 64 (taken here by ports this test holds on the
/// learner's key) is told the plane is full and what to do instead, keeps trying, and joins
/// once there is room: the run then finishes with it alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_beyond_a_full_shared_memory_plane_says_so_and_joins_once_there_is_room() {
    let dir = tempfile::tempdir().unwrap();
    let extra = [
        "--algo",
        "ppo",
        "--set",
        "steps_per_iteration=512",
        "--set",
        "eval_every=0",
        // The registration made here by hand lapses soon after the run ends.
        "--lease-seconds",
        "3",
    ];
    let (mut learner_proc, url) = learner_in(dir.path(), "1024", &extra, &[]);
    let mut c = client(&url).await;
    let key = registered(&mut c, 1).await.shm_key;
    let taken: Vec<_> = (0..ptn_transport::shm::MAX_ACTORS)
        .map(|i| {
            ptn_transport::shm::ActorPorts::open(&key, Default::default())
                .unwrap_or_else(|e| panic!("port {i} of {key}: {e}"))
        })
        .collect();
    let log = dir.path().join("actor.log");
    let _actor = actor_logging(&url, 1, &[], "shm", std::fs::File::create(&log).unwrap());
    let full = "the shared-memory plane is full";
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::fs::read_to_string(&log).unwrap().matches(full).count() < 2 {
        assert!(
            Instant::now() < deadline,
            "the actor never said twice that the plane is full; its log:\n{}",
            std::fs::read_to_string(&log).unwrap()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let said = std::fs::read_to_string(&log).unwrap();
    assert!(said.contains("--transport grpc"), "{said}");
    let before = status(&mut c).await;
    assert_eq!(
        (before.global_step, before.segments_accepted),
        (0, 0),
        "nothing arrived through the full plane"
    );

    drop(taken);
    assert!(
        wait_exit(&mut learner_proc, 120).success(),
        "the learner finishes the run with the actor that joined; its log:\n{}",
        std::fs::read_to_string(&log).unwrap()
    );
    assert_eq!(iterations(&dir.path().join("run")), [1, 2]);
}

/// A well-formed one-step segment of one InvertedPendulum environment.
fn segment(version: u64) -> Segment {
    let stats = |dim: usize| {
        Some(Stats {
            count: 1.0,
            mean: Some(Matrix::from_f64(1, dim, &vec![0.0; dim])),
            var: Some(Matrix::from_f64(1, dim, &vec![1.0; dim])),
        })
    };
    Segment {
        protocol: V1,
        actor_id: "test".into(),
        task: "InvertedPendulum-v4".into(),
        weights_version: version,
        num_envs: 1,
        steps: 2048,
        obs: Some(Matrix::from_f32(2048, 4, &vec![0.0; 2048 * 4])),
        actions: Some(Matrix::from_f32(2048, 1, &vec![0.0; 2048])),
        log_probs: Some(Matrix::from_f32(2048, 1, &vec![-1.0; 2048])),
        rewards: Some(Matrix::from_f32(2048, 1, &vec![1.0; 2048])),
        terminated: vec![0u8; 2048].into(),
        truncated: vec![0u8; 2048].into(),
        truncated_samples: vec![],
        truncated_obs: Some(Matrix::from_f32(0, 4, &[])),
        last_obs: Some(Matrix::from_f32(1, 4, &[0.0; 4])),
        obs_stats: stats(4),
        return_stats: stats(1),
        episodes: vec![],
        registration_id: 0,
        sequence: 0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_segments_are_refused_counted_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, url) = learner_in(dir.path(), "20480", &[], &[]);
    let mut c = client(&url).await;
    let mut cases: Vec<(Segment, &str)> = Vec::new();
    let mut s = segment(0);
    s.task = "Hopper-v4".into();
    cases.push((s, "task: this learner trains InvertedPendulum-v4"));
    let mut s = segment(0);
    s.obs = Some(Matrix::from_f32(2048, 5, &vec![0.0; 2048 * 5]));
    cases.push((s, "obs: expected 4 columns, got 5"));
    let mut s = segment(0);
    let mut rewards = vec![1.0f32; 2048];
    rewards[7] = f32::NAN;
    s.rewards = Some(Matrix::from_f32(2048, 1, &rewards));
    cases.push((s, "rewards: value at row 7, column 0 is NaN"));
    // Finite, but past what the learner's f32 targets can sum: every step would be skipped.
    let mut s = segment(0);
    let mut rewards = vec![1.0f32; 2048];
    rewards[9] = 3e38;
    s.rewards = Some(Matrix::from_f32(2048, 1, &rewards));
    cases.push((
        s,
        "rewards: value at row 9, column 0 is 3e38, of magnitude 1.1258999e15 or more",
    ));
    let mut s = segment(0);
    s.steps = 100;
    cases.push((
        s,
        "steps: this learner takes segments of 2048 steps, got 100",
    ));
    let mut s = segment(0);
    s.terminated = vec![0u8; 10].into();
    cases.push((s, "terminated: expected 2048 bytes"));
    let mut s = segment(0);
    let mut flags = vec![0u8; 2048];
    flags[3] = 7;
    s.truncated = flags.into();
    cases.push((s, "truncated[3] is 7"));
    let mut s = segment(0);
    s.truncated_samples = vec![5];
    s.truncated_obs = Some(Matrix::from_f32(1, 4, &[0.0; 4]));
    cases.push((s, "truncated_samples[0] = 5 is not a truncated sample"));
    cases.push((segment(99), "weights_version 99 is unknown"));
    let mut s = segment(0);
    s.protocol = 0;
    cases.push((s, "protocol"));
    let mut s = segment(0);
    s.obs_stats.as_mut().unwrap().count = f64::INFINITY;
    cases.push((s, "obs_stats.count must lie in 0..=2048"));
    // Finite but extreme statistics would make the learner's normaliser, and so every
    // later weights version, non-finite.
    let mut s = segment(0);
    s.obs_stats.as_mut().unwrap().count = 4096.0;
    cases.push((
        s,
        "obs_stats.count must lie in 0..=2048 (the segment's samples)",
    ));
    let mut s = segment(0);
    s.obs_stats.as_mut().unwrap().mean = Some(Matrix::from_f64(1, 4, &[0.0, 1e200, 0.0, 0.0]));
    cases.push((s, "obs_stats.mean[1] is"));
    let mut s = segment(0);
    s.return_stats.as_mut().unwrap().var = Some(Matrix::from_f64(1, 1, &[1e308]));
    cases.push((s, "return_stats.var[0] is"));
    let mut s = segment(0);
    s.obs_stats.as_mut().unwrap().var = Some(Matrix::from_f64(1, 3, &[1.0; 3]));
    cases.push((s, "obs_stats.var: expected 4 columns, got 3"));
    let mut s = segment(0);
    s.return_stats.as_mut().unwrap().mean = None;
    cases.push((s, "return_stats.mean is missing"));
    let mut s = segment(0);
    s.actor_id = "a".repeat(200);
    cases.push((s, "actor_id is 200 bytes; at most 128"));
    let mut s = segment(0);
    let episode = ptn_proto::FinishedEpisode {
        step: 0,
        env: 0,
        total_reward: 1.0,
        length: 1,
        truncated: false,
    };
    s.episodes = vec![episode; 2049];
    cases.push((s, "episodes: 2049 finished episodes in 2048 samples"));
    // A return no rewards could sum to, which would leave the learning curve undrawable.
    let mut s = segment(0);
    s.episodes = vec![ptn_proto::FinishedEpisode {
        step: 2047,
        total_reward: 1e308,
        ..episode
    }];
    cases.push((s, "episodes[0].total_reward is 1e308"));
    // Bytes that are no segment at all: cut short, and a field of a wire type none has.
    let not_segments = [vec![0x0a, 0xff], vec![0x0f, 0x00]];
    // And one past the learner's 64 MiB message limit, refused from its length alone.
    let oversized = vec![0u8; (64 << 20) + 1];
    // And frames whose compression flag this server does not take: 2 is no flag at all, 1
    // claims a compression the call never named; and a stream ended inside a frame, whose
    // header promises 100 bytes and three follow. gRPC has these refused as INTERNAL.
    let bad_frames = [
        (vec![2, 0, 0, 0, 0], "invalid compression flag: 2"),
        (vec![1, 0, 0, 0, 0], "compressed-flag but no grpc-encoding"),
        (vec![0, 0, 0, 0, 100, 0x0a, 0x01, 0x41], "Unexpected EOF"),
    ];
    let expected_rejections = (cases.len() + not_segments.len() + bad_frames.len() + 1) as u64;
    let addr = url
        .trim_start_matches("http://")
        .parse()
        .expect("a loopback address");
    for (frame, needle) in bad_frames {
        let status = common::post_raw_body(addr, "/ptn.v1.Learner/UploadSegments", frame).await;
        assert_eq!(status.code(), Code::Internal, "{}", status.message());
        assert!(
            status.message().contains(needle),
            "expected '{needle}' in: {}",
            status.message()
        );
    }
    let channel = Channel::from_shared(url.clone()).unwrap();
    let sent = common::send_raw_frames(
        channel.connect().await.unwrap(),
        "/ptn.v1.Learner/UploadSegments",
        vec![oversized],
    );
    let refusal = sent.await.expect_err("a segment past the limit is refused");
    assert_eq!(refusal.code(), Code::OutOfRange, "{}", refusal.message());
    assert!(
        refusal.message().contains("too large"),
        "{}",
        refusal.message()
    );
    for frame in not_segments {
        let channel = Channel::from_shared(url.clone()).unwrap();
        let sent = common::send_raw_frames(
            channel.connect().await.unwrap(),
            "/ptn.v1.Learner/UploadSegments",
            vec![frame],
        );
        let status = sent
            .await
            .expect_err("bytes that are no segment are refused");
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(
            status
                .message()
                .contains("the message does not decode as a ptn.v1.Segment"),
            "{}",
            status.message()
        );
    }
    for (bad, needle) in cases {
        let result = c.upload_segments(tokio_stream::iter(vec![bad])).await;
        let status = result.expect_err("a bad segment is refused");
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(
            status.message().contains(needle),
            "expected '{needle}' in: {}",
            status.message()
        );
    }
    let s = status(&mut c).await;
    assert_eq!(
        (s.segments_rejected, s.segments_accepted, s.weights_version),
        (expected_rejections, 0, 0)
    );

    // A good segment of a registered actor still goes in, and learning proceeds from it.
    let id = register(&mut c, 1).await;
    let summary = c
        .upload_segments(tokio_stream::iter(vec![tagged(segment(0), id, 0)]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(summary.queued, 1);
    wait_for(&mut c, 30, "an update from the good segment", |s| {
        s.weights_version == 1
    })
    .await;
}

/// Registers an actor of `num_envs` environments by hand; returns the learner's answer.
async fn registered(c: &mut LearnerClient<Channel>, num_envs: u32) -> RegisterResponse {
    c.register(RegisterRequest {
        protocol: V1,
        // The id `segment` gives its segments.
        actor_id: "test".into(),
        num_envs,
        ..Default::default()
    })
    .await
    .unwrap()
    .into_inner()
}

/// Registers an actor of `num_envs` environments by hand; returns its registration id.
async fn register(c: &mut LearnerClient<Channel>, num_envs: u32) -> u64 {
    registered(c, num_envs).await.registration_id
}

/// One heartbeat of registration `id`, answered.
async fn heartbeat(c: &mut LearnerClient<Channel>, id: u64) -> ptn_proto::HeartbeatResponse {
    c.heartbeat(HeartbeatRequest {
        protocol: V1,
        registration_id: id,
    })
    .await
    .unwrap()
    .into_inner()
}

fn tagged(mut s: Segment, registration_id: u64, sequence: u64) -> Segment {
    s.registration_id = registration_id;
    s.sequence = sequence;
    s
}

/// Uploads one segment; the call's status.
async fn upload(c: &mut LearnerClient<Channel>, s: Segment) -> Result<u64, tonic::Status> {
    c.upload_segments(tokio_stream::iter(vec![s]))
        .await
        .map(|r| r.into_inner().queued)
}

/// Segments are learned from once: one without a registration, of a registration the learner
/// never gave, with more environments than its actor registered, naming another actor, or
/// repeating a sequence number is refused and counted; a gap in the numbers is counted as lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replays_strangers_and_lies_about_the_registration_are_refused_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, url) = learner_in(dir.path(), "204800", &[], &[]);
    let mut c = client(&url).await;
    let request = |actor_id: String, num_envs, shared_memory| RegisterRequest {
        protocol: V1,
        actor_id,
        num_envs,
        shared_memory,
    };
    for (registration, needle) in [
        // An actor id names its actor in the learner's logs: it may neither flood nor forge
        // them.
        (
            request("x".repeat(100_000), 1, false),
            "actor_id is 100000 bytes; at most 128",
        ),
        (
            request("a\nFAKE LOG LINE".to_owned(), 1, false),
            "actor_id holds the control character '\\n'",
        ),
        // Segments of 2000 environments × 2048 steps would be refused for their size, every
        // one: the registration is, naming how many environments fit.
        (
            request("wide".into(), 2000, false),
            "past the learner's 64 MiB message limit; an actor of this run may step about 873 environments",
        ),
    ] {
        let status = c.register(registration).await.expect_err(needle);
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(status.message().contains(needle), "{}", status.message());
    }
    // Over shared memory gRPC's limit does not apply.
    c.register(request("wide".into(), 2000, true))
        .await
        .expect("shared memory takes it");
    let id = register(&mut c, 1).await;
    let refused = |result: Result<u64, tonic::Status>, code: Code, needle: &str| {
        let status = result.expect_err(needle);
        assert_eq!(status.code(), code, "{}", status.message());
        assert!(
            status.message().contains(needle),
            "wanted '{needle}' in: {}",
            status.message()
        );
    };
    refused(
        upload(&mut c, segment(0)).await,
        Code::FailedPrecondition,
        "register first",
    );
    refused(
        upload(&mut c, tagged(segment(0), id ^ 1, 0)).await,
        Code::FailedPrecondition,
        "unknown",
    );
    let two_envs = register(&mut c, 2).await;
    refused(
        upload(&mut c, tagged(segment(0), two_envs, 0)).await,
        Code::InvalidArgument,
        "registered 2 environments, the segment has 1",
    );
    // A segment that names another actor than its registration's would be logged as theirs.
    let mut forged = tagged(segment(0), id, 0);
    forged.actor_id = "someone-else".into();
    refused(
        upload(&mut c, forged).await,
        Code::InvalidArgument,
        "is actor test's, the segment says someone-else",
    );
    assert_eq!(upload(&mut c, tagged(segment(0), id, 0)).await.unwrap(), 1);
    refused(
        upload(&mut c, tagged(segment(0), id, 0)).await,
        Code::AlreadyExists,
        "already received",
    );
    wait_for(&mut c, 30, "the first iteration", |s| {
        s.weights_version == 1
    })
    .await;
    // Sequence numbers 1 and 2 never arrive.
    assert_eq!(upload(&mut c, tagged(segment(1), id, 3)).await.unwrap(), 1);
    let s = wait_for(&mut c, 30, "the second iteration", |s| {
        s.weights_version == 2
    })
    .await;
    assert_eq!(
        (
            s.segments_accepted,
            s.segments_rejected,
            s.segments_replayed,
            s.segments_lost
        ),
        (2, 5, 1, 2),
        "{s:?}"
    );
    assert_eq!(s.segments_dropped_stale, 0, "{s:?}");
}

/// `actors_connected` counts registered actors with a live lease, not streams: idle upload
/// streams add nothing, a registration that never sends lapses within the 10 s lease, and an
/// actor that stops answering (SIGSTOP) is dropped within 15 s, then registers again once it
/// runs on.
/// An asynchronous PPO learner with one single-environment actor, once it has learned from
/// the actor.
struct OneActor {
    learner: Proc,
    actor: Proc,
    client: LearnerClient<Channel>,
    /// The learner's status then.
    before: LearnerStatusResponse,
}

async fn one_actor_training(run: &Path) -> OneActor {
    let (learner, url) = async_learner("ppo", 1, run);
    let mut client = client(&url).await;
    let actor = actor(&url, 1, &[]);
    let before = wait_for(&mut client, 30, "the actor", |s| {
        s.actors_connected == 1 && s.weights_version >= 1
    })
    .await;
    OneActor {
        learner,
        actor,
        client,
        before,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_actor_is_dropped_within_its_lease_and_streams_are_not_actors() {
    let dir = tempfile::tempdir().unwrap();
    let OneActor {
        learner: _learner,
        actor,
        client: mut c,
        ..
    } = one_actor_training(&dir.path().join("run")).await;
    let mut idle = Vec::new();
    for _ in 0..50 {
        let mut stream_client = c.clone();
        idle.push(tokio::spawn(async move {
            stream_client
                .upload_segments(tokio_stream::pending::<Segment>())
                .await
        }));
    }
    let silent = register(&mut c, 1).await;
    let started = Instant::now();
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(
        status(&mut c).await.actors_connected,
        2,
        "streams are not actors"
    );
    wait_for(&mut c, 15, "the silent registration to lapse", |s| {
        s.actors_connected == 1
    })
    .await;
    assert!(
        started.elapsed() >= Duration::from_secs(9),
        "lapsed early: {:?}",
        started.elapsed()
    );
    let lapsed = c
        .heartbeat(HeartbeatRequest {
            protocol: V1,
            registration_id: silent,
        })
        .await
        .expect_err("a lapsed registration is gone");
    assert_eq!(lapsed.code(), Code::FailedPrecondition);

    let pid = actor.0.id() as i32;
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let stopped = Instant::now();
    wait_for(&mut c, 15, "the stopped actor to be dropped", |s| {
        s.actors_connected == 0
    })
    .await;
    println!("a stopped actor was dropped after {:?}", stopped.elapsed());
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let before = status(&mut c).await.weights_version;
    wait_for(&mut c, 30, "the actor to register again and train", |s| {
        s.actors_connected == 1 && s.weights_version >= before + 2
    })
    .await;
    for stream in idle {
        stream.abort();
    }
}

/// A learner stopped together with its actor, for longer than the 10 s lease (as a paused
/// machine, a starved container or a suspended host would be), keeps the actor's registration
/// once both run on: the learner's own stall is not charged to the lease, so nothing is
/// dropped or refused and training goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_stopped_with_its_actor_keeps_the_actors_lease() {
    let dir = tempfile::tempdir().unwrap();
    let OneActor {
        learner,
        actor,
        client: mut c,
        before,
    } = one_actor_training(&dir.path().join("run")).await;
    let pids = [learner.0.id() as i32, actor.0.id() as i32];
    for pid in pids {
        // SAFETY: signalling our own children.
        unsafe { libc::kill(pid, libc::SIGSTOP) };
    }
    tokio::time::sleep(Duration::from_secs(12)).await;
    for pid in pids {
        // SAFETY: as above.
        unsafe { libc::kill(pid, libc::SIGCONT) };
    }
    let resumed = Instant::now();
    while resumed.elapsed() < Duration::from_secs(3) {
        let s = status(&mut c).await;
        assert_eq!(
            (s.actors_connected, s.segments_rejected),
            (1, before.segments_rejected),
            "{:?} after both resumed: {s:?}",
            resumed.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    wait_for(&mut c, 30, "training to go on", |s| {
        s.weights_version >= before.weights_version + 2
    })
    .await;
}

/// When the run is finished the learner tells its actors, which exit 0 (instead of retrying a
/// learner that is gone), and every segment learned from is counted once: accepted × segment
/// size is the run's steps, on both transports.
#[test]
fn actors_exit_0_when_the_run_is_finished_and_accepted_segments_are_the_steps_learned() {
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, url, log) = learner_with_log(&[
        "--algo",
        "ppo",
        "--steps",
        "20480",
        "--set",
        "num_envs=2",
        "--set",
        "steps_per_iteration=512",
        "--set",
        "eval_every=0",
        "--mode",
        "async",
        "--run-dir",
        dir.path().join("run").to_str().unwrap(),
    ]);
    let logs = ["grpc", "shm"].map(|transport| dir.path().join(format!("actor-{transport}.log")));
    let mut actors = [("grpc", &logs[0]), ("shm", &logs[1])].map(|(transport, file)| {
        let file = std::fs::File::create(file).unwrap();
        actor_logging(&url, 1, &[], transport, file)
    });
    assert!(
        wait_exit(&mut learner, 120).success(),
        "the learner finishes"
    );
    for (actor, file) in actors.iter_mut().zip(&logs) {
        let status = common::exit_within(&mut actor.0, 15, || {
            format!(
                "{} after the learner exited; its log:\n{}\nthe learner's:\n{}",
                file.display(),
                std::fs::read_to_string(file).unwrap_or_default(),
                log.lock().unwrap().join("\n")
            )
        });
        assert!(
            status.success(),
            "an actor told the run is finished exits 0: {status}"
        );
    }
    let log = log.lock().unwrap().join("\n");
    let field = |name| common::closing_count(&log, name);
    // 40 iterations of two 256-step segments.
    assert_eq!(field("accepted"), 80, "{log}");
    assert_eq!(
        (field("rejected"), field("replayed"), field("lost")),
        (0, 0, 0),
        "{log}"
    );
}

/// An actor wider than the run (3 environments for num_envs = 1) is warned about, and every
/// synchronous iteration still learns from exactly n steps: one environment of its segment.
#[test]
fn an_actor_wider_than_the_run_is_warned_about_and_iterations_stay_n_steps() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (mut learner, url, log) = learner_with_log(&[
        "--algo",
        "ppo",
        "--steps",
        "2048",
        "--set",
        "num_envs=1",
        "--set",
        "steps_per_iteration=512",
        "--set",
        "eval_every=0",
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    let mut actor = actor(&url, 3, &[]);
    assert!(
        wait_exit(&mut learner, 120).success(),
        "the learner finishes"
    );
    assert!(wait_exit(&mut actor, 15).success());
    let steps: Vec<String> = rows(&run, "progress.csv")
        .iter()
        .map(|r| r.split(',').nth(1).unwrap().to_owned())
        .collect();
    assert_eq!(steps, ["512", "1024", "1536", "2048"]);
    let log = log.lock().unwrap().join("\n");
    assert!(
        log.contains("the actor steps 3 environments, more than the run takes"),
        "{log}"
    );
    assert_eq!(common::closing_count(&log, "accepted"), 4, "{log}");
}

/// A learner of one 2048-step iteration, run in `dir`, finished by one segment uploaded by
/// hand under the registration it returns, which has not yet heard that the run is finished.
async fn a_finished_run(dir: &Path) -> (Proc, LearnerClient<Channel>, RegisterResponse) {
    let (learner, url) = learner_in(dir, "2048", &["--set", "eval_every=0"], &[]);
    let mut c = client(&url).await;
    let answer = registered(&mut c, 1).await;
    let id = answer.registration_id;
    assert_eq!(upload(&mut c, tagged(segment(0), id, 0)).await.unwrap(), 1);
    wait_for(&mut c, 60, "the run's one iteration", |s| s.run_finished).await;
    (learner, c, answer)
}

/// A segment arriving after the last iteration ends its upload as a success that says the
/// run is finished (an actor then stops at once, even one whose heartbeat has not yet heard),
/// and the learner still waits for the registration's heartbeat before it exits.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_after_the_run_is_finished_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut c, registered) = a_finished_run(dir.path()).await;
    let id = registered.registration_id;
    let late = c
        .upload_segments(tokio_stream::iter(vec![tagged(segment(1), id, 1)]))
        .await
        .expect("a late segment ends its upload cleanly")
        .into_inner();
    assert!(late.run_finished, "{late:?}");
    assert_eq!(late.queued, 0, "{late:?}");
    assert!(
        learner.0.try_wait().unwrap().is_none(),
        "the learner waits for its actor to hear"
    );
    assert!(heartbeat(&mut c, id).await.run_finished);
    assert!(wait_exit(&mut learner, 15).success(), "the learner exits 0");
}

/// Shared-memory segments sent after the run is finished are still taken (and dropped) until
/// the learner exits: an actor's send waits while the learner's buffer of its segments is
/// full, and a learner that stopped taking them at the end left such an actor waiting for
/// good, never hearing that the run was over.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shared_memory_segments_after_the_run_are_taken_until_the_learner_exits() {
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut c, reply) = a_finished_run(dir.path()).await;
    assert!(
        !reply.shm_key.is_empty(),
        "the learner serves shared memory"
    );
    let id = reply.registration_id;

    // Twice as many segments as the learner's buffer holds, on a thread of their own.
    let expect = ptn_transport::Expect {
        task: ptn_tasks::TaskId::InvertedPendulum,
        obs_dim: 4,
        act_dim: 1,
        steps: 2048,
        max_envs: 1,
        newest_version: 1,
    };
    let late = ptn_transport::decode_segment(&segment(1), &expect).unwrap();
    let key = reply.shm_key.clone();
    let (sent, sends) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let ports = ptn_transport::shm::ActorPorts::open(&key, Default::default()).unwrap();
        for sequence in 1..=16 {
            let tag = ptn_transport::Tag {
                registration: id,
                sequence,
            };
            let result = ports.send_segment(&late, ptn_tasks::TaskId::InvertedPendulum, tag);
            if sent.send(result).is_err() {
                return;
            }
        }
    });
    for k in 1..=16 {
        let result = sends
            .recv_timeout(Duration::from_secs(10))
            .unwrap_or_else(|_| panic!("send {k} of 16 after the run still waits after 10 s"));
        result.unwrap_or_else(|e| panic!("send {k}: {e}"));
    }
    // The registration hears the run is finished; the learner then exits 0.
    assert!(heartbeat(&mut c, id).await.run_finished);
    assert!(wait_exit(&mut learner, 30).success());
}

/// [`learner`], keeping every line it logs.
#[allow(clippy::zombie_processes)] // killed and waited for when its Proc drops
fn learner_with_log(
    args: &[&str],
) -> (Proc, String, std::sync::Arc<std::sync::Mutex<Vec<String>>>) {
    let mut child = ptn()
        .args([
            "train",
            "--listen",
            "127.0.0.1:0",
            "--env",
            "InvertedPendulum-v4",
        ])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let (url_tx, url_rx) = std::sync::mpsc::channel();
    let reader = BufReader::new(child.stderr.take().unwrap());
    std::thread::spawn({
        let log = log.clone();
        move || {
            for line in reader.lines().map_while(Result::ok) {
                if let Some(addr) = line.trim().strip_prefix("learner listening on ") {
                    let _ = url_tx.send(format!("http://{addr}"));
                }
                log.lock().unwrap().push(line);
            }
        }
    });
    let url = url_rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the learner listens");
    (Proc(child), url, log)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_shared_token_is_required_on_every_call() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, url) = learner_in(dir.path(), "20480", &[], &[("PTN_TOKEN", "s3cret")]);
    let mut c = client(&url).await;
    let status = c
        .status(LearnerStatusRequest { protocol: V1 })
        .await
        .expect_err("no token");
    assert_eq!(status.code(), Code::Unauthenticated);
    let mut request = tonic::Request::new(RegisterRequest {
        protocol: V1,
        actor_id: "x".into(),
        num_envs: 1,
        ..Default::default()
    });
    request
        .metadata_mut()
        .insert("authorization", "Bearer wrong".parse().unwrap());
    assert_eq!(
        c.register(request).await.expect_err("wrong token").code(),
        Code::Unauthenticated
    );
    let mut request = tonic::Request::new(LearnerStatusRequest { protocol: V1 });
    request
        .metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    c.status(request).await.expect("the right token passes");

    // An actor with the wrong token gives up with a clear error; with the right one it trains.
    let mut wrong = Proc(
        ptn()
            .args(["actor", "--learner", &url, "--num-envs", "1"])
            .env("PTN_TOKEN", "nope")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(!wait_exit(&mut wrong, 30).success());
    let mut refusal = String::new();
    let mut stderr = wrong.0.stderr.take().unwrap();
    std::io::Read::read_to_string(&mut stderr, &mut refusal).unwrap();
    assert!(
        refusal.contains("the learner refused this actor"),
        "{refusal}"
    );

    // An evaluator following with the wrong token says so (once), naming where tokens come from.
    let mut evaluator = evaluator_following(&url, "nope")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = evaluator.stderr.take().unwrap();
    let _evaluator = Proc(evaluator);
    let (lines, received) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = lines.send(line);
        }
    });
    let refusal = loop {
        let line = received
            .recv_timeout(Duration::from_secs(30))
            .expect("the evaluator reports the refusal within 30 s");
        if line.contains("refused the weights stream") {
            break line;
        }
    };
    assert!(refusal.contains("PTN_TOKEN"), "{refusal}");
    let _right = actor(&url, 1, &[("PTN_TOKEN", "s3cret")]);
    let mut authed = LearnerClient::with_interceptor(
        Channel::from_shared(url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap(),
        |mut r: tonic::Request<()>| {
            r.metadata_mut()
                .insert("authorization", "Bearer s3cret".parse().unwrap());
            Ok(r)
        },
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let s = authed
            .status(LearnerStatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner();
        if s.weights_version >= 2 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no training with the right token: {s:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_evaluator_follows_the_learners_published_weights() {
    use ptn_proto::evaluator_client::EvaluatorClient;
    let dir = tempfile::tempdir().unwrap();
    // A run far longer than the test, which ends it: the learner must still be there when
    // the evaluator starts following it, however fast the machine trains.
    let (_learner, url) = learner_in(
        dir.path(),
        "10240000",
        &["--algo", "ptn", "--set", "steps_per_iteration=512"],
        &[("PTN_TOKEN", "t0k")],
    );
    let _actor = actor(&url, 1, &[("PTN_TOKEN", "t0k")]);
    let mut evaluator = evaluator_following(&url, "t0k")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(evaluator.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let _evaluator = Proc(evaluator);
    let addr = format!(
        "http://{}",
        line.trim().strip_prefix("evaluator listening on ").unwrap()
    );
    // The evaluator asks its own callers for the token it follows the learner with.
    let mut client = EvaluatorClient::with_interceptor(
        Channel::from_shared(addr).unwrap().connect().await.unwrap(),
        |mut r: tonic::Request<()>| {
            r.metadata_mut()
                .insert("authorization", "Bearer t0k".parse().unwrap());
            Ok(r)
        },
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut versions = Vec::new();
    loop {
        let s = client
            .status(ptn_proto::StatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner();
        if versions.last() != Some(&s.weights_version) {
            versions.push(s.weights_version);
        }
        if s.weights_version >= 3 {
            assert_eq!(s.task, "InvertedPendulum-v4");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the evaluator saw versions {versions:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let request = ptn_proto::ActRequest {
        protocol: V1,
        observations: Some(Matrix::from_f64(1, 4, &[0.0; 4])),
        policy: Some(ptn_proto::Policy {
            kind: Some(ptn_proto::policy::Kind::Mean(Default::default())),
        }),
        seed: 0,
        plain_values: false,
    };
    let reply = client.act(request).await.unwrap().into_inner();
    assert!(reply.weights_version >= 3, "acts with the followed weights");
}

/// The transfer benchmark runs all three hand-offs to their end and prints a figure for each
/// and the ratios between them (a short run: its numbers mean nothing here).
#[test]
fn the_transfer_benchmark_measures_every_transport() {
    let output = common::succeed(ptn().args([
        "bench",
        "distributed",
        "--transfer-only",
        "--env",
        "InvertedPendulum-v4",
        "--segments",
        "40",
        "--rounds",
        "3",
    ]));
    let text = String::from_utf8(output.stdout).unwrap();
    for transport in ["gRPC on loopback", "iceoryx2", "plain memory"] {
        let line = text
            .lines()
            .find(|l| l.contains(&format!("median, {transport}")))
            .unwrap_or_else(|| panic!("no median for {transport} in:\n{text}"));
        let rate: f64 = line
            .split_whitespace()
            .rev()
            .nth(3)
            .unwrap()
            .parse()
            .unwrap();
        assert!(rate > 0.0, "{line}");
        assert_eq!(
            text.matches(&format!(", {transport}")).count(),
            4,
            "three rounds and a median of {transport} in:\n{text}"
        );
    }
    assert!(text.contains("shared memory / gRPC (medians):"), "{text}");
    assert!(text.contains("against the plain memory hand-off"), "{text}");
    let cache = text
        .lines()
        .find(|l| l.contains("one segment in this core's cache"))
        .unwrap_or_else(|| panic!("no in-cache check figures in:\n{text}"));
    let micros: Vec<f64> = cache
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    assert!(
        micros.len() == 4 && micros.iter().all(|&us| us > 0.0),
        "{cache}"
    );
}

/// Mutual TLS: a learner given `--tls-client-ca` answers only clients that present a
/// certificate its CA signed (here through `ptn health`), and no plain-text client at all.
#[test]
fn a_learner_with_a_client_ca_answers_only_clients_with_a_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    common::succeed(
        Command::new("bash")
            .arg(common::repo_root().join("deploy/certs.sh"))
            .args(["--out", certs.to_str().unwrap()]),
    );
    let file = |name: &str| certs.join(name).to_str().unwrap().to_owned();
    let (_learner, url) = learner_in(
        dir.path(),
        "204800",
        &[
            "--tls-cert",
            &file("server.pem"),
            "--tls-key",
            &file("server.key"),
            "--tls-client-ca",
            &file("ca.pem"),
        ],
        &[],
    );
    let https = url.replacen("http://", "https://", 1);
    let health = |extra: &[&str], addr: &str| {
        ptn()
            .args(["health", "--addr", addr, "--tls-ca", &file("ca.pem")])
            .args(extra)
            .output()
            .unwrap()
    };
    let anonymous = health(&[], &https);
    assert!(
        !anonymous.status.success(),
        "no client certificate, no answer"
    );
    let with_cert = health(
        &[
            "--tls-client-cert",
            &file("client.pem"),
            "--tls-client-key",
            &file("client.key"),
        ],
        &https,
    );
    assert!(
        with_cert.status.success(),
        "{}",
        String::from_utf8_lossy(&with_cert.stderr)
    );
    let plain = ptn().args(["health", "--addr", &url]).output().unwrap();
    assert!(!plain.status.success(), "plain text reaches no TLS server");
    // A server certificate is no client certificate: the wrong key usage is refused too.
    let server_as_client = health(
        &[
            "--tls-client-cert",
            &file("server.pem"),
            "--tls-client-key",
            &file("server.key"),
        ],
        &https,
    );
    assert!(
        !server_as_client.status.success(),
        "a server certificate passed as a client's"
    );
    // A key of another certificate is named as such when the server starts.
    common::fail_saying(
        ptn()
            .args(["evaluator", "--listen", "127.0.0.1:0", "--weights"])
            .arg(
                common::repo_root()
                    .join("results/reproduce/zoo/InvertedPendulum-v4-ppo-s0.safetensors"),
            )
            .args([
                "--tls-cert",
                &file("server.pem"),
                "--tls-key",
                &file("client.key"),
            ]),
        "--tls-key is not the private key of --tls-cert's certificate",
    );
}

/// `ptn bench ingest`, short: every stream count gets a gRPC row and a shared-memory row (or
/// the reason it has none), with figures that could only come from segments taken in, and
/// stream counts it cannot run are refused before anything starts.
#[test]
fn the_ingest_benchmark_measures_every_stream_count() {
    let output = common::succeed(ptn().args([
        "bench",
        "ingest",
        "--env",
        "InvertedPendulum-v4",
        "--streams",
        "1,3,70",
        "--seconds",
        "0.5",
    ]));
    let text = String::from_utf8(output.stdout).unwrap();
    let row = |transport: &str, streams: &str| {
        text.lines()
            .find(|l| {
                let mut words = l.split_whitespace();
                words.next() == Some(transport) && words.next() == Some(streams)
            })
            .unwrap_or_else(|| panic!("no {transport} row for {streams} streams in:\n{text}"))
    };
    for (transport, streams) in [
        ("gRPC", "1"),
        ("gRPC", "3"),
        ("gRPC", "70"),
        ("shm", "1"),
        ("shm", "3"),
    ] {
        let line = row(transport, streams);
        let figures: Vec<f64> = line
            .split_whitespace()
            .filter_map(|w| w.parse().ok())
            .collect();
        // streams, accepted/s, MB/s, p50, p99, learner cores, learner MB, generator cores
        assert_eq!(figures.len(), 8, "{line}");
        assert!(figures[1] > 0.0, "segments were accepted: {line}");
        assert!(
            figures[3] > 0.0 && figures[4] >= figures[3],
            "latencies: {line}"
        );
        assert!(
            figures[5] > 0.0 && figures[6] > 0.0,
            "the learner's CPU and memory: {line}"
        );
    }
    assert!(row("shm", "70").contains("skipped: the shared-memory plane takes at most 64 actors"));
    let feeds = text
        .lines()
        .find(|l| l.starts_with("one learner's ingest feeds"))
        .unwrap_or_else(|| panic!("no conclusion in:\n{text}"));
    let actors: f64 = feeds.split_whitespace().nth(4).unwrap().parse().unwrap();
    assert!(actors > 0.0, "{feeds}");
    for (flag, value, complaint) in [
        ("--streams", "0", "0 is not in 1..=4096"),
        ("--streams", "4097", "4097 is not in 1..=4096"),
        ("--seconds", "nan", "must be a number of seconds"),
    ] {
        let refused = ptn()
            .args(["bench", "ingest", flag, value])
            .output()
            .unwrap();
        assert!(!refused.status.success(), "{flag} {value}");
        let error = String::from_utf8_lossy(&refused.stderr);
        assert!(error.contains(complaint), "{flag} {value}: {error}");
    }
    // The other benchmarks refuse, before measuring, what they could not run or would ignore.
    for (args, says) in [
        (&["learner", "--full-run", "0"][..], "0 is not in 2048.."),
        (&["learner", "--runs", "elsewhere"], "--full-run <FULL_RUN>"),
        (&["distributed", "--steps", "0"], "0 is not in 2048.."),
        (
            &["distributed", "--transfer-only", "--steps", "4096"],
            "cannot be used with",
        ),
    ] {
        common::fail_saying(ptn().arg("bench").args(args), says);
    }
}
