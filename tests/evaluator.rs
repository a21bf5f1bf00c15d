//! The evaluator service for real: `ptn evaluator` on a loopback port over small checkpoints
//! trained here, every RPC called through a gRPC client, and every refusal checked for its
//! status code and a message naming the field.

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ptn_proto::evaluator_client::EvaluatorClient;
use ptn_proto::{ActRequest, EvaluateRequest, Matrix, Protocol, StatusRequest, TreeParams, policy};
use tonic::Code;
use tonic::transport::Channel;

const V1: i32 = Protocol::V1 as i32;

fn ptn() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ptn"))
}

fn train(dir: &Path, algo: &str) {
    train_with(dir, algo, &[]);
}

/// [`train`] with more `--set` settings.
fn train_with(dir: &Path, algo: &str, settings: &[&str]) {
    let mut command = ptn();
    command
        .args([
            "train",
            "--env",
            "InvertedPendulum-v4",
            "--algo",
            algo,
            "--steps",
            "4096",
            "--run-dir",
        ])
        .arg(dir)
        .args([
            "--set",
            "steps_per_iteration=1024",
            "--set",
            "checkpoint_every=1",
        ]);
    for setting in settings {
        command.args(["--set", setting]);
    }
    common::succeed(&mut command);
}

/// A running `ptn evaluator`, killed on drop.
struct Server {
    child: Child,
    addr: String,
}

impl Server {
    fn start(args: &[&str]) -> Server {
        Server::run(ptn().args(args))
    }

    /// Runs `ptn evaluator --listen 127.0.0.1:0` with what `command` adds (after `ptn`).
    fn run(command: &mut Command) -> Server {
        Server::run_logging(command, Stdio::null())
    }

    /// As [`Server::run`], its log (stderr) going to `log`.
    fn run_logging(command: &mut Command, log: impl Into<Stdio>) -> Server {
        let mut evaluator = ptn();
        evaluator.args(["evaluator", "--listen", "127.0.0.1:0"]);
        evaluator.args(command.get_args());
        for (key, value) in command.get_envs() {
            match value {
                Some(value) => evaluator.env(key, value),
                None => evaluator.env_remove(key),
            };
        }
        let mut child = evaluator
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .trim()
            .strip_prefix("evaluator listening on ")
            .unwrap_or_else(|| panic!("unexpected: {line}"));
        Server {
            addr: format!("http://{addr}"),
            child,
        }
    }

    async fn channel(&self) -> Channel {
        Channel::from_shared(self.addr.clone())
            .unwrap()
            .connect()
            .await
            .unwrap()
    }

    async fn client(&self) -> EvaluatorClient<Channel> {
        EvaluatorClient::new(self.channel().await)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn mean() -> Option<ptn_proto::Policy> {
    Some(ptn_proto::Policy {
        kind: Some(policy::Kind::Mean(Default::default())),
    })
}

fn tree(depth: u32, branches: u32, lambda: f64) -> Option<ptn_proto::Policy> {
    Some(ptn_proto::Policy {
        kind: Some(policy::Kind::Tree(TreeParams {
            depth,
            branches,
            lambda,
            delta: 0.0,
            backup: ptn_proto::Backup::PiQ as i32,
        })),
    })
}

fn act(rows: usize, cols: usize, policy: Option<ptn_proto::Policy>) -> ActRequest {
    let obs: Vec<f64> = (0..rows * cols)
        .map(|i| (i as f64 * 0.01).sin() * 0.05)
        .collect();
    ActRequest {
        protocol: V1,
        observations: Some(Matrix::from_f64(rows, cols, &obs)),
        policy,
        seed: 7,
        plain_values: false,
    }
}

fn assert_refused<T: std::fmt::Debug>(result: Result<T, tonic::Status>, code: Code, needle: &str) {
    let status = result.expect_err("the request should be refused");
    assert_eq!(status.code(), code, "{}", status.message());
    assert!(
        status.message().contains(needle),
        "expected '{needle}' in: {}",
        status.message()
    );
}

/// Waits until the evaluator runs no evaluation, failing with `why` after `within`.
async fn no_evaluation_within(client: &mut EvaluatorClient<Channel>, within: Duration, why: &str) {
    let deadline = Instant::now() + within;
    loop {
        let status = client
            .status(StatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner();
        if status.running_evaluations == 0 {
            return;
        }
        assert!(Instant::now() < deadline, "{why}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_answers_and_every_bad_request_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (ptn_run, ppo_run) = (dir.path().join("ptn"), dir.path().join("ppo"));
    train(&ptn_run, "ptn");
    train(&ppo_run, "ppo");
    let server = Server::start(&[
        "--weights",
        ptn_run.to_str().unwrap(),
        "--max-episodes",
        "50",
        "--max-jobs",
        "1",
    ]);
    let mut client = server.client().await;

    // `ptn eval` whose reader is gone (`| head`): a quiet end, not a panic.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let cut_off = ptn()
        .args(["eval", "--addr", &server.addr, "status"])
        .stdout(writer)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&cut_off.stderr);
    assert!(cut_off.status.success() && stderr.is_empty(), "{stderr}");

    // `ptn eval act` as typed: negative numbers are values, not flags.
    let acted = common::succeed(ptn().args([
        "eval",
        "--addr",
        &server.addr,
        "act",
        "--obs",
        "-0.1,0,-0.2,0",
        "--policy",
        "mean",
    ]));
    assert!(!acted.stdout.is_empty());
    // A bad tree, and tree flags with a policy that plans no tree (refused, not ignored).
    for (flags, says) in [
        (
            &["--lambda", "-0.5"][..],
            "lambda must lie in [0, 1], got -0.5",
        ),
        (
            &["--policy", "mean", "--depth", "3", "--backup", "q"],
            "--depth, --backup: flags of the tree policy, but --policy mean plans no tree",
        ),
        (
            &["--policy", "mean", "--seed", "3"],
            "--seed draws the sample and tree policies' actions; --policy mean draws none",
        ),
    ] {
        common::fail_saying(
            ptn()
                .args(["eval", "--addr", &server.addr, "act", "--obs", "0,0,0,0"])
                .args(flags),
            says,
        );
    }
    // 100 kB of bad number (about what one argument may hold) is quoted in a line.
    let long = format!("0,0,0,{}", "9".repeat(100_000) + "x");
    let stderr = common::fail_saying(
        ptn().args(["eval", "--addr", &server.addr, "act", "--obs", &long]),
        "--obs #1: '9999",
    );
    assert!(
        stderr.len() < 1000 && stderr.contains("(100001 bytes) is not a number"),
        "{}",
        stderr.len()
    );

    // Status.
    let status = client
        .status(StatusRequest { protocol: V1 })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (
            status.weights_version,
            status.task.as_str(),
            status.algo.as_str()
        ),
        (4, "InvertedPendulum-v4", "ptn")
    );
    assert!(status.can_plan);
    assert_eq!((status.obs_dim, status.act_dim), (4, 1));

    // Health, as orchestrators ask it.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "ptn.v1.Evaluator".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        reply.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    // Act: the mean policy, then the tree, deterministic for a seed.
    let reply = client.act(act(3, 4, mean())).await.unwrap().into_inner();
    let actions = reply.actions.unwrap();
    assert_eq!(
        (actions.rows, actions.cols, reply.weights_version),
        (3, 1, 4)
    );
    assert!(reply.root_values.is_none());
    let reply = client
        .act(act(3, 4, tree(2, 3, 0.95)))
        .await
        .unwrap()
        .into_inner();
    let (root_values, root_actions) = (reply.root_values.unwrap(), reply.root_actions.unwrap());
    assert_eq!((root_values.rows, root_values.cols), (3, 3));
    assert_eq!((root_actions.rows, root_actions.cols), (3, 3));
    let chosen = reply.actions.unwrap().to_f32();
    for (row, action) in chosen.iter().enumerate() {
        let values = &root_values.to_f32()[row * 3..row * 3 + 3];
        let best = (0..3)
            .max_by(|&a, &b| values[a].total_cmp(&values[b]))
            .unwrap();
        assert_eq!(
            *action,
            root_actions.to_f32()[row * 3 + best],
            "the chosen action is the best root branch"
        );
    }
    let again = client
        .act(act(3, 4, tree(2, 3, 0.95)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        again.actions.unwrap().to_f32(),
        chosen,
        "same seed, same plan"
    );
    // 64 rows × 25 leaves: planned in blocks of rows on several threads, each still acting
    // with its best root branch, and the same seed still giving the same plan.
    let large = || act(64, 4, tree(2, 5, 0.95));
    let first = client.act(large()).await.unwrap().into_inner();
    let second = client.act(large()).await.unwrap().into_inner();
    let chosen = first.actions.unwrap().to_f32();
    assert_eq!(chosen.len(), 64);
    assert_eq!(
        second.actions.unwrap().to_f32(),
        chosen,
        "same seed, same plan across threads"
    );
    let (values, branches) = (
        first.root_values.unwrap().to_f32(),
        first.root_actions.unwrap().to_f32(),
    );
    for (row, action) in chosen.iter().enumerate() {
        let row_values = &values[row * 5..row * 5 + 5];
        let best = (0..5)
            .max_by(|&a, &b| row_values[a].total_cmp(&row_values[b]).then(b.cmp(&a)))
            .unwrap();
        assert_eq!(
            *action,
            branches[row * 5 + best],
            "row {row}: the best root branch"
        );
    }

    // Evaluate streams one message per episode, then the summary.
    let mut stream = client
        .evaluate(EvaluateRequest {
            protocol: V1,
            task: "InvertedPendulum-v4".into(),
            episodes: 3,
            seed: 1,
            policy: mean(),
        })
        .await
        .unwrap()
        .into_inner();
    let mut done = vec![];
    let mut summary = None;
    while let Some(progress) = stream.message().await.unwrap() {
        if let Some(episode) = progress.episode {
            done.push((progress.episodes_done, episode.length));
        }
        summary = summary.or(progress.summary);
    }
    assert_eq!(done.iter().map(|d| d.0).collect::<Vec<_>>(), vec![1, 2, 3]);
    let summary = summary.expect("a summary at the end");
    assert_eq!(summary.returns.len(), 3);
    assert_eq!(
        summary.lengths,
        done.iter().map(|d| d.1).collect::<Vec<_>>()
    );
    let mean_return = summary.returns.iter().sum::<f64>() / 3.0;
    assert!((summary.mean_return - mean_return).abs() < 1e-9);

    // Refusals: INVALID_ARGUMENT naming the field, and nothing else changes.
    let mut wrong_protocol = act(1, 4, mean());
    wrong_protocol.protocol = 0;
    assert_refused(
        client.act(wrong_protocol).await,
        Code::InvalidArgument,
        "protocol",
    );
    assert_refused(
        client.act(act(2, 5, mean())).await,
        Code::InvalidArgument,
        "observations: InvertedPendulum-v4 has 4-wide",
    );
    // The width is checked before the matrix is read: a wrong width is refused as such even
    // when its data would not convert.
    let mut wide_and_short = act(2, 5, mean());
    wide_and_short.observations.as_mut().unwrap().data = vec![0u8; 12].into();
    assert_refused(
        client.act(wide_and_short).await,
        Code::InvalidArgument,
        "observations: InvertedPendulum-v4 has 4-wide",
    );
    let mut nan = act(2, 4, mean());
    nan.observations = Some(Matrix::from_f64(
        2,
        4,
        &[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, f64::INFINITY],
    ));
    assert_refused(
        client.act(nan).await,
        Code::InvalidArgument,
        "observations: value at row 0, column 2 is NaN",
    );
    let mut short = act(2, 4, mean());
    short.observations.as_mut().unwrap().data = vec![0u8; 12].into();
    assert_refused(
        client.act(short).await,
        Code::InvalidArgument,
        "need 64 bytes, got 12",
    );
    assert_refused(
        client.act(act(1, 4, None)).await,
        Code::InvalidArgument,
        "policy is missing",
    );
    assert_refused(
        client.act(act(1, 4, tree(2, 0, 0.95))).await,
        Code::InvalidArgument,
        "policy.tree.branches",
    );
    // Rows × b^d must not overflow while the call is sized, before the limits are checked.
    assert_refused(
        client.act(act(2, 4, tree(8, u32::MAX, 0.95))).await,
        Code::InvalidArgument,
        "policy.tree.branches",
    );
    assert_refused(
        client.act(act(1, 4, tree(0, 3, 0.95))).await,
        Code::InvalidArgument,
        "policy.tree.depth",
    );
    assert_refused(
        client.act(act(1, 4, tree(3, 64, 0.95))).await,
        Code::InvalidArgument,
        "262144 leaves exceeds the limit of 4096",
    );
    assert_refused(
        client.act(act(1, 4, tree(2, 3, 1.5))).await,
        Code::InvalidArgument,
        "policy.tree.lambda",
    );
    // Finite as f64, infinite in the planner's f32.
    let mut huge_delta = tree(2, 3, 0.95);
    if let Some(policy::Kind::Tree(t)) = huge_delta.as_mut().and_then(|p| p.kind.as_mut()) {
        t.delta = 1e39;
    }
    assert_refused(
        client.act(act(1, 4, huge_delta)).await,
        Code::InvalidArgument,
        "policy.tree.delta must lie in [0, 1e3], got 1e39",
    );
    let eval = |task: &str, episodes: u32| EvaluateRequest {
        protocol: V1,
        task: task.into(),
        episodes,
        seed: 0,
        policy: mean(),
    };
    assert_refused(
        client.evaluate(eval("Pendulum-v1", 3)).await,
        Code::InvalidArgument,
        "task: unknown task 'Pendulum-v1'",
    );
    assert_refused(
        client.evaluate(eval("Hopper-v4", 3)).await,
        Code::InvalidArgument,
        "task: the loaded weights are for InvertedPendulum-v4",
    );
    assert_refused(
        client.evaluate(eval("InvertedPendulum-v4", 0)).await,
        Code::InvalidArgument,
        "episodes must lie in 1..=50",
    );
    assert_refused(
        client.evaluate(eval("InvertedPendulum-v4", 51)).await,
        Code::InvalidArgument,
        "episodes must lie in 1..=50",
    );

    // A long evaluation holds the one job slot; a second is refused; dropping the first
    // cancels it and frees the slot.
    let mut long = client
        .evaluate(eval("InvertedPendulum-v4", 50))
        .await
        .unwrap()
        .into_inner();
    long.message().await.unwrap();
    assert_refused(
        client.evaluate(eval("InvertedPendulum-v4", 3)).await,
        Code::ResourceExhausted,
        "evaluations are running",
    );
    drop(long);
    no_evaluation_within(
        &mut client,
        Duration::from_secs(20),
        "the dropped evaluation was not cancelled",
    )
    .await;
    let served = client
        .status(StatusRequest { protocol: V1 })
        .await
        .unwrap()
        .into_inner();
    assert!(served.queries_served >= 6, "{}", served.queries_served);
    drop(server);

    // A PPO model has no transition model: the tree policy is refused, the mean is fine.
    // (Loaded through the run's `checkpoints/latest` pointer, which names its checkpoint.)
    let latest = ppo_run.join("checkpoints/latest");
    let ppo = Server::start(&["--weights", latest.to_str().unwrap()]);
    let mut client = ppo.client().await;
    assert_refused(
        client.act(act(1, 4, tree(2, 3, 0.95))).await,
        Code::InvalidArgument,
        "ppo model has no transition model",
    );
    client.act(act(1, 4, mean())).await.unwrap();
}

/// A client that leaves in the middle of an episode stops its evaluation there, not when the
/// episode would end: one HalfCheetah-v4 episode is 1 000 steps, each planning a tree of
/// 64² = 4 096 leaves (8 s on this project's two-core machine), and the slot is free at the
/// next step.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_stops_mid_episode_when_its_client_leaves() {
    let weights =
        common::repo_root().join("results/reproduce/zoo/HalfCheetah-v4-ptn-s0.safetensors");
    let server = Server::start(&["--weights", weights.to_str().unwrap()]);
    let mut client = server.client().await;
    let running = |mut c: EvaluatorClient<Channel>| async move {
        c.status(StatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner()
            .running_evaluations
    };
    let stream = client
        .evaluate(EvaluateRequest {
            protocol: V1,
            task: "HalfCheetah-v4".into(),
            episodes: 1,
            seed: 0,
            policy: tree(2, 64, 0.95),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(running(client.clone()).await, 1);
    tokio::time::sleep(Duration::from_millis(500)).await;
    drop(stream);
    no_evaluation_within(
        &mut client,
        Duration::from_secs(2),
        "the evaluation went on planning for its gone client",
    )
    .await;
}

/// An actor given the evaluator's address for its learner's stops at once and says so: no
/// retry would find a learner at an address that serves another service.
#[test]
fn an_actor_pointed_at_the_evaluator_stops_and_says_it_is_no_learner() {
    let weights =
        common::repo_root().join("results/reproduce/zoo/InvertedPendulum-v4-ptn-s0.safetensors");
    let server = Server::start(&["--weights", weights.to_str().unwrap()]);
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("actor.log");
    let mut actor = common::Proc(
        ptn()
            .args(["actor", "--learner", &server.addr])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let said = || std::fs::read_to_string(&log).unwrap();
    let status = common::exit_within(&mut actor.0, 30, said);
    let stderr = said();
    assert!(
        !status.success() && stderr.contains("the address does not serve a PTN learner"),
        "{status}: {stderr}"
    );
}

/// A client that stays connected but stops reading an `Evaluate` stream (its HTTP/2 window
/// full) is taken to be gone once it has read nothing for `--reader-patience-s`: its job slot
/// is freed for others after that one wait, and what it reads later is a stream cut short,
/// with no summary.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_stops_reading_frees_its_evaluation_slot() {
    let weights =
        common::repo_root().join("results/reproduce/zoo/InvertedPendulum-v4-ptn-s0.safetensors");
    let server = Server::start(&[
        "--weights",
        weights.to_str().unwrap(),
        "--max-jobs",
        "1",
        "--reader-patience-s",
        "2",
    ]);
    // A window of 64 bytes holds about three progress messages.
    let stalled = Channel::from_shared(server.addr.clone())
        .unwrap()
        .initial_stream_window_size(64)
        .initial_connection_window_size(64)
        .connect()
        .await
        .unwrap();
    let episodes = 500;
    let request = EvaluateRequest {
        protocol: V1,
        task: "InvertedPendulum-v4".into(),
        episodes,
        seed: 0,
        policy: mean(),
    };
    let called = Instant::now();
    let mut stream = EvaluatorClient::new(stalled)
        .evaluate(request.clone())
        .await
        .unwrap()
        .into_inner();
    let mut client = server.client().await;
    assert_refused(
        client.evaluate(request.clone()).await,
        Code::ResourceExhausted,
        "evaluations are running",
    );
    // Eight episodes end on each step of 1 000 (the parallel environments): the slot must
    // be freed after one wait of 2 s, not one a finished episode.
    no_evaluation_within(
        &mut client,
        Duration::from_secs(8).saturating_sub(called.elapsed()),
        "the evaluation of a client that reads nothing kept its slot past its patience",
    )
    .await;
    let mut read = 0;
    while let Some(message) = stream.message().await.unwrap() {
        assert!(
            message.summary.is_none(),
            "the stalled evaluation ran to its end"
        );
        read += 1;
    }
    assert!(read < episodes, "{read} messages");
    // The slot is free: a reading client's evaluation runs to its summary.
    let mut fresh = client
        .evaluate(EvaluateRequest {
            episodes: 2,
            ..request
        })
        .await
        .unwrap()
        .into_inner();
    let mut summary = None;
    while let Some(message) = fresh.message().await.unwrap() {
        summary = message.summary.or(summary);
    }
    assert_eq!(summary.expect("a summary").returns.len(), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn follows_the_weights_a_run_publishes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let server = Server::start(&[
        "--weights",
        run.to_str().unwrap(),
        "--follow",
        "--poll-ms",
        "100",
    ]);
    let mut client = server.client().await;
    assert_refused(
        client.act(act(1, 4, mean())).await,
        Code::Unavailable,
        "no weights loaded yet",
    );
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "ptn.v1.Evaluator".into(),
        })
        .await
        .unwrap();
    assert_eq!(
        reply.into_inner().status,
        tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
    );

    train(&run, "ptn");
    serves_version(&mut client, 4).await;
    let reply = client
        .act(act(2, 4, tree(2, 2, 0.95)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.weights_version, 4);
}

/// Waits (20 s at most) until the evaluator serves weights `version`.
async fn serves_version(client: &mut EvaluatorClient<Channel>, version: u64) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let s = client
            .status(StatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner();
        if s.weights_version == version {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "the evaluator never picked up weights {version} (at {})",
            s.weights_version
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A followed run whose checkpoints stop being readable is warned about, once, and the last
/// weights loaded stay served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_followed_run_that_breaks_is_warned_about_and_its_last_weights_stay() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    train(&run, "ptn");
    let log = dir.path().join("evaluator.log");
    let server = Server::run_logging(
        Command::new("ptn").args([
            "--weights",
            run.to_str().unwrap(),
            "--follow",
            "--poll-ms",
            "50",
        ]),
        std::fs::File::create(&log).unwrap(),
    );
    let mut client = server.client().await;
    serves_version(&mut client, 4).await;
    std::fs::write(
        run.join("checkpoints/latest"),
        "checkpoint-999999.safetensors\n",
    )
    .unwrap();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let said = std::fs::read_to_string(&log).unwrap();
    assert_eq!(
        said.matches("the followed weights cannot be read, the last loaded stay served")
            .count(),
        1,
        "{said}"
    );
    assert!(said.contains("checkpoint-999999.safetensors"), "{said}");
    assert_eq!(
        client
            .act(act(1, 4, mean()))
            .await
            .unwrap()
            .into_inner()
            .weights_version,
        4
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_and_undecodable_messages_are_refused_and_the_server_carries_on() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    train(&run, "ptn");
    let server = Server::start(&[
        "--weights",
        run.to_str().unwrap(),
        "--max-message-mib",
        "1",
        "--max-rows",
        "100000",
    ]);
    let mut client = server.client().await;
    let big = act(40_000, 4, mean()); // 1.28 MB of observations
    let status = client.act(big).await.expect_err("over the message limit");
    assert_ne!(status.code(), Code::Ok);
    // An ActRequest whose observations field (2) is a varint, which no message field is.
    let sent = common::send_raw_frames(
        server.channel().await,
        "/ptn.v1.Evaluator/Act",
        vec![vec![0x10, 0x01]],
    );
    assert_refused(
        sent.await,
        Code::InvalidArgument,
        "the message does not decode as a ptn.v1.ActRequest",
    );
    client
        .act(act(1, 4, mean()))
        .await
        .expect("the server still answers");
}

#[test]
fn weights_that_do_not_load_end_the_evaluator_before_it_says_it_listens() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.safetensors");
    std::fs::write(&bad, b"not a checkpoint").unwrap();
    let out = ptn()
        .args(["evaluator", "--listen", "127.0.0.1:0", "--weights"])
        .arg(&bad)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(!out.status.success(), "it exited with {:?}", out.status);
    assert!(
        stderr.contains("loading weights from") && stderr.contains("broken.safetensors"),
        "{stderr}"
    );
    assert!(!stdout.contains("listening"), "{stdout}");
}

/// A limit of 0 would refuse every call (and a poll of 0 ms spin): each is refused at start.
#[test]
fn limits_no_call_could_pass_are_refused_before_the_evaluator_starts() {
    for flag in [
        "--max-rows",
        "--max-leaves",
        "--max-episodes",
        "--max-jobs",
        "--max-leaves-in-flight",
        "--poll-ms",
    ] {
        let stderr = common::fail_saying(
            ptn()
                .args(["evaluator", "--listen", "127.0.0.1:0", flag, "0"])
                .args(["--weights", "never-read.safetensors"]),
            flag,
        );
        assert!(stderr.contains("0 is not in 1.."), "{flag}: {stderr}");
    }
    // Flags of the link to a learner do nothing without one: refused, not ignored.
    common::fail_saying(
        ptn()
            .args(["evaluator", "--listen", "127.0.0.1:0", "--tls-ca", "ca.pem"])
            .args(["--weights", "never-read.safetensors"]),
        "--tls-ca applies to the link to a learner (--learner); an evaluator of --weights has none",
    );
    // Nor are the flags of following a run folder taken without one.
    for (args, says) in [
        (
            &["--weights", "never-read.safetensors", "--poll-ms", "5"][..],
            "--poll-ms is how often --follow looks for new weights; give --follow too",
        ),
        (
            &["--learner", "http://127.0.0.1:9", "--follow"],
            "--follow watches a --weights run folder",
        ),
    ] {
        common::fail_saying(
            ptn()
                .args(["evaluator", "--listen", "127.0.0.1:0"])
                .args(args),
            says,
        );
    }
}

/// Every folder named `zoo` under `results/` (the grid's, its ablations', Table 3's), each
/// holding a `manifest.json`.
fn zoo_folders(dir: &std::path::Path, found: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if !path.is_dir() {
            continue;
        }
        if path.file_name().is_some_and(|n| n == "zoo") {
            found.push(path);
        } else {
            zoo_folders(&path, found);
        }
    }
}

/// Every policy of every committed model zoo (`results/reproduce/zoo/` and the other results
/// folders' zoos) loads in the evaluator as it stands, says what it is, answers `Act` with
/// actions of its task's width and runs an `Evaluate` episode.
#[tokio::test]
async fn every_zoo_policy_is_served() {
    let mut zoos = Vec::new();
    zoo_folders(&common::repo_root().join("results"), &mut zoos);
    zoos.sort();
    let grid = common::repo_root().join("results/reproduce/zoo");
    assert!(zoos.contains(&grid), "no zoo at {}", grid.display());
    let mut served = 0;
    for zoo in &zoos {
        served += serve_zoo(zoo).await;
    }
    eprintln!("served {served} zoo policies from {} zoos", zoos.len());
}

/// Serves every entry of one zoo (see [`every_zoo_policy_is_served`]); returns how many.
async fn serve_zoo(zoo: &std::path::Path) -> usize {
    let manifest_path = zoo.join("manifest.json");
    let manifest: Vec<serde_json::Value> = serde_json::from_str(
        &std::fs::read_to_string(&manifest_path)
            .unwrap_or_else(|e| panic!("{}: {e}", manifest_path.display())),
    )
    .unwrap_or_else(|e| panic!("{}: {e}", manifest_path.display()));
    if zoo.ends_with("results/reproduce/zoo") {
        assert!(
            !manifest.is_empty(),
            "the grid's zoo manifest lists no policy"
        );
    }
    let listed: Vec<&str> = manifest
        .iter()
        .map(|e| e["file"].as_str().unwrap())
        .collect();
    for file in std::fs::read_dir(zoo).unwrap() {
        let name = file.unwrap().file_name().into_string().unwrap();
        assert!(
            !name.ends_with(".safetensors") || listed.contains(&name.as_str()),
            "{name} is in {} but not in its manifest",
            zoo.display()
        );
    }
    for entry in &manifest {
        let file = zoo.join(entry["file"].as_str().unwrap());
        let task: ptn_tasks::TaskId = entry["task"].as_str().unwrap().parse().unwrap();
        let server = Server::start(&["--weights", file.to_str().unwrap()]);
        let mut client = server.client().await;
        let status = client
            .status(StatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            (status.task.as_str(), status.algo.as_str()),
            (
                entry["task"].as_str().unwrap(),
                entry["algo"].as_str().unwrap()
            ),
            "{}",
            file.display()
        );
        let reply = client
            .act(act(2, task.obs_dim(), mean()))
            .await
            .unwrap_or_else(|e| panic!("{}: {e}", file.display()))
            .into_inner();
        let actions = reply.actions.unwrap();
        assert_eq!((actions.rows, actions.cols), (2, task.act_dim() as u32));
        assert!(actions.to_f32().iter().all(|a| a.is_finite()));
        let mut stream = client
            .evaluate(EvaluateRequest {
                protocol: V1,
                task: task.to_string(),
                episodes: 1,
                seed: 1,
                policy: mean(),
            })
            .await
            .unwrap()
            .into_inner();
        let mut summary = None;
        while let Some(progress) = stream.message().await.unwrap() {
            summary = summary.or(progress.summary);
        }
        let summary = summary.expect("an evaluation ends with its summary");
        assert!(summary.returns.len() == 1 && summary.mean_return.is_finite());
    }
    manifest.len()
}

/// Server reflection answers in both protocols (v1, and v1alpha that Python's
/// grpcio-reflection speaks), listing the services this port serves and no others.
#[tokio::test]
async fn reflection_lists_this_ports_services_in_v1_and_v1alpha() {
    use tonic_reflection::pb::{v1, v1alpha};
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("ppo");
    train(&run, "ppo");
    let server = Server::start(&["--weights", run.to_str().unwrap()]);
    let want = [
        "grpc.health.v1.Health",
        "grpc.reflection.v1.ServerReflection",
        "grpc.reflection.v1alpha.ServerReflection",
        "ptn.v1.Evaluator",
    ];

    // The two protocols' messages have the same shape in two packages.
    macro_rules! services {
        ($pb:ident) => {{
            use $pb::server_reflection_request::MessageRequest;
            use $pb::server_reflection_response::MessageResponse;
            let mut client =
                $pb::server_reflection_client::ServerReflectionClient::new(server.channel().await);
            let request = $pb::ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut replies = client
                .server_reflection_info(tokio_stream::iter([request]))
                .await
                .unwrap()
                .into_inner();
            let reply = replies.message().await.unwrap().unwrap().message_response;
            let Some(MessageResponse::ListServicesResponse(list)) = reply else {
                panic!("{}: no service list", stringify!($pb));
            };
            let mut names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
            names.sort();
            names
        }};
    }
    assert_eq!(services!(v1), want, "v1");
    assert_eq!(services!(v1alpha), want, "v1alpha");
}

/// `ptn experiment correlation` (Table 1) on a small PTN reports the four readings of the
/// π–Q correlation (Pearson on π, on log π, Spearman, Pearson on π against π-Q's Q⁰) and the
/// last one's control (π against √π), each a finite mean within [−1, 1].
#[test]
fn table1_reports_four_readings_of_the_correlation() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("ptn");
    train(&run, "ptn");
    let out = dir.path().join("tables");
    common::succeed(
        ptn()
            .args(["experiment", "correlation", "--weights"])
            .arg(&run)
            .args(["--steps", "40", "--actions", "8", "--out"])
            .arg(&out),
    );
    let csv = std::fs::read_to_string(out.join("table1.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let readings: Vec<&str> = rows.iter().map(|r| r[6]).collect();
    assert_eq!(
        readings,
        [
            "pearson_pi",
            "pearson_log_pi",
            "spearman",
            "pearson_pi_piq",
            "pearson_pi_sqrt_pi"
        ],
        "{csv}"
    );
    for row in &rows {
        assert_eq!(row[4], "40", "states: {csv}");
        assert_eq!(row[11], "pytorch", "the model's init: {csv}");
        let mean: f64 = row[7].parse().unwrap();
        assert!((-1.0..=1.0).contains(&mean), "{csv}");
    }
    // One action per state has nothing to correlate over, no state gives no table, and
    // sizes past memory would abort: each is refused at once (one action used to loop for
    // ever), and nothing is written.
    let refused = dir.path().join("refused");
    for (steps, actions, needle) in [
        ("40", "1", "at least 2 actions per state"),
        ("0", "8", "at least one state"),
        ("1000000000", "8", "at most 1000000 states"),
        ("18446744073709551615", "8", "at most 1000000 states"),
        ("40", "100000", "at most 10000 actions per state"),
    ] {
        let mut command = ptn();
        command
            .args(["experiment", "correlation", "--weights"])
            .arg(&run)
            .args(["--steps", steps, "--actions", actions, "--out"])
            .arg(&refused);
        common::fail_saying(&mut command, needle);
    }
    assert!(!refused.exists());
    let md = std::fs::read_to_string(out.join("table1.md")).unwrap();
    assert!(
        md.contains("| Pearson, log π |")
            && md.contains("| Spearman |")
            && md.contains("| Pearson, π against π-Q's Q⁰ |"),
        "{md}"
    );
}

/// `ptn experiment branching` (Table 2) over two models of one task: every cell of both
/// backups and the four b is the mean ± std of the models' own mean returns, each listed; a
/// model that cannot be loaded is named and nothing is written.
#[test]
fn table2_averages_several_models_of_one_task() {
    let dir = tempfile::tempdir().unwrap();
    let (first, second) = (dir.path().join("ptn-a"), dir.path().join("ptn-b"));
    train(&first, "ptn");
    train(&second, "ptn");
    let out = dir.path().join("tables");
    common::succeed(
        ptn()
            .args(["experiment", "branching", "--episodes", "2", "--weights"])
            .arg(&first)
            .arg("--weights")
            .arg(&second)
            .arg("--out")
            .arg(&out),
    );
    let csv = std::fs::read_to_string(out.join("table2.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let cells: Vec<(&str, &str)> = rows.iter().map(|r| (r[1], r[2])).collect();
    let want: Vec<(&str, &str)> = ["PiQ", "Q"]
        .iter()
        .flat_map(|b| ["1", "2", "3", "5"].map(|n| (*b, n)))
        .collect();
    assert_eq!(cells, want, "{csv}");
    for row in &rows {
        assert_eq!((row[3], row[4]), ("2", "2"), "models, episodes: {csv}");
        assert_eq!(row[10], "pytorch", "the models' init: {csv}");
        let means: Vec<f64> = row[9].split(';').map(|x| x.parse().unwrap()).collect();
        assert_eq!(means.len(), 2, "{csv}");
        let (mean, std): (f64, f64) = (row[5].parse().unwrap(), row[6].parse().unwrap());
        let want_mean = (means[0] + means[1]) / 2.0;
        assert!((mean - want_mean).abs() < 1e-2, "{csv}");
        assert!(
            (std - (means[0] - means[1]).abs() / 2.0).abs() < 1e-2,
            "{csv}"
        );
    }
    let md = std::fs::read_to_string(out.join("table2.md")).unwrap();
    assert!(md.contains("over the models' mean returns"), "{md}");

    // Refused, by name, before anything is written.
    let refused = |second: &Path, needle: &str| {
        let untouched = dir.path().join("untouched");
        common::fail_saying(
            ptn()
                .args(["experiment", "branching", "--episodes", "1", "--weights"])
                .arg(&first)
                .arg("--weights")
                .arg(second)
                .arg("--out")
                .arg(&untouched),
            needle,
        );
        assert!(!untouched.exists());
    };
    refused(&dir.path().join("no-such-run"), "no-such-run");
    refused(&first, "is given twice");
    // A model from another init is another experiment: its cell would average two.
    let other_init = dir.path().join("ptn-kaiming");
    train_with(&other_init, "ptn", &["weight_init=kaiming-relu"]);
    refused(&other_init, "ptn d=2 from kaiming-relu, ");
    // An --out that cannot take the table is refused before the work, not after it.
    let file = dir.path().join("a-file");
    std::fs::write(&file, "kept").unwrap();
    common::fail_saying(
        ptn()
            .args(["experiment", "branching", "--episodes", "1", "--weights"])
            .arg(&first)
            .arg("--out")
            .arg(&file),
        "is not a folder",
    );
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "kept");
}

/// The counter `name` of a Prometheus text page served at `addr`.
fn scrape(addr: std::net::SocketAddr, name: &str) -> Option<f64> {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).ok()?;
    stream.write_all(b"GET /metrics HTTP/1.0\r\n\r\n").ok()?;
    let mut page = String::new();
    stream.read_to_string(&mut page).ok()?;
    page.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

/// Adds `authorization: Bearer <token>` to a request.
fn with_token<T>(message: T, token: &str) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    request
        .metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    request
}

/// A free loopback address (for the metrics endpoint).
fn free_addr() -> std::net::SocketAddr {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
}

/// With a token set, Act, Evaluate and Status need it (health and reflection stay open).
/// Planning is bounded across calls: while one call at the per-call limit plans, a second is
/// refused with RESOURCE_EXHAUSTED, a small Act and the health check still answer at once,
/// and dropping the large call, or its deadline passing, stops its work.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_evaluator_requires_its_token_and_bounds_the_work_in_flight() {
    use tonic_health::pb::health_client::HealthClient;
    let weights = common::repo_root().join("results/reproduce/zoo/Walker2d-v4-ptn-s0.safetensors");
    let metrics = free_addr();
    let server = Server::run(
        Command::new("ptn")
            .arg("--weights")
            .arg(&weights)
            .args(["--metrics-listen", &metrics.to_string()])
            .env("PTN_TOKEN", "evaluator-secret"),
    );
    let mut client = server.client().await;
    let obs_dim = 17;

    // No token, a wrong one, a garbage header: refused on every call.
    assert_refused(
        client.status(StatusRequest { protocol: V1 }).await,
        Code::Unauthenticated,
        "authorization",
    );
    assert_refused(
        client.act(act(1, obs_dim, mean())).await,
        Code::Unauthenticated,
        "authorization",
    );
    let evaluate = EvaluateRequest {
        protocol: V1,
        task: "Walker2d-v4".into(),
        episodes: 1,
        seed: 0,
        policy: mean(),
    };
    assert_refused(
        client.evaluate(evaluate.clone()).await,
        Code::Unauthenticated,
        "authorization",
    );
    assert_refused(
        client
            .act(with_token(act(1, obs_dim, mean()), "wrong"))
            .await,
        Code::Unauthenticated,
        "wrong token",
    );
    let mut garbage = tonic::Request::new(act(1, obs_dim, mean()));
    garbage
        .metadata_mut()
        .insert("authorization", "Basic x".parse().unwrap());
    assert_refused(
        client.act(garbage).await,
        Code::Unauthenticated,
        "authorization",
    );
    let health = HealthClient::new(server.channel().await)
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health needs no token")
        .into_inner();
    assert_eq!(
        health.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    client
        .status(with_token(
            StatusRequest { protocol: V1 },
            "evaluator-secret",
        ))
        .await
        .expect("the right token passes");

    // 256 observations × 64² leaves: the per-call limit, tens of seconds of planning here.
    let large = move || with_token(act(256, obs_dim, tree(2, 64, 0.95)), "evaluator-secret");
    let in_flight = || scrape(metrics, "ptn_evaluator_leaves_in_flight").unwrap_or(-1.0);
    let mut first = server.client().await;
    let running = tokio::spawn(async move { first.act(large()).await });
    let deadline = Instant::now() + Duration::from_secs(20);
    while in_flight() < 1_048_576.0 {
        assert!(
            Instant::now() < deadline,
            "the large call never started: {}",
            in_flight()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_refused(client.act(large()).await, Code::ResourceExhausted, "bound");
    let mut small = Vec::new();
    for _ in 0..5 {
        let started = Instant::now();
        client
            .act(with_token(
                act(1, obs_dim, tree(2, 5, 0.95)),
                "evaluator-secret",
            ))
            .await
            .expect("a small call goes through beside the large one");
        small.push(started.elapsed());
    }
    small.sort();
    println!("small Act beside a large one: median {:?}", small[2]);
    assert!(
        small[2] < Duration::from_millis(50),
        "small Act latencies {small:?}"
    );
    let started = Instant::now();
    HealthClient::new(server.channel().await)
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health answers while planning runs");
    assert!(
        started.elapsed() < Duration::from_millis(200),
        "{:?}",
        started.elapsed()
    );

    // The client goes away: the work stops (within a piece of planning).
    running.abort();
    let stopped_by = Instant::now() + Duration::from_secs(10);
    while in_flight() != 0.0 {
        assert!(
            Instant::now() < stopped_by,
            "the abandoned call kept planning"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // A deadline ends the call and its work alike.
    let mut request = large();
    request.set_timeout(Duration::from_millis(500));
    let err = client.act(request).await.expect_err("past its deadline");
    assert!(
        matches!(err.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{err:?}"
    );
    let stopped_by = Instant::now() + Duration::from_secs(10);
    while in_flight() != 0.0 {
        assert!(
            Instant::now() < stopped_by,
            "the call past its deadline kept planning"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A Python client built from proto/ptn.proto with stock grpcio-tools (tests/python) discovers
/// the evaluator by reflection and calls Act over TLS with the token, in the byte form and as
/// a JSON request with plain numbers; without the token it is refused, and a plain-text client
/// cannot talk to the TLS port at all.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_python_grpc_client_finds_and_calls_the_evaluator_over_tls_with_the_token() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    common::succeed(
        Command::new("bash")
            .arg(common::repo_root().join("deploy/certs.sh"))
            .args(["--out", certs.to_str().unwrap()]),
    );
    let token = dir.path().join("token");
    std::fs::write(&token, "python-secret\n").unwrap();
    let weights = common::repo_root().join("results/reproduce/zoo/Walker2d-v4-ptn-s0.safetensors");
    let server = Server::run(
        Command::new("ptn")
            .arg("--weights")
            .arg(&weights)
            .arg("--token-file")
            .arg(&token)
            .arg("--tls-cert")
            .arg(certs.join("server.pem"))
            .arg("--tls-key")
            .arg(certs.join("server.key")),
    );
    let plain = Channel::from_shared(server.addr.clone())
        .unwrap()
        .connect()
        .await;
    let refused = match plain {
        Err(_) => true,
        Ok(channel) => EvaluatorClient::new(channel)
            .status(StatusRequest { protocol: V1 })
            .await
            .is_err(),
    };
    assert!(refused, "a plain-text client got through to the TLS port");
    // `ptn eval` given the http:// address says what to write instead.
    common::fail_saying(
        ptn()
            .args(["eval", "--addr", &server.addr, "--token-file"])
            .arg(&token)
            .arg("status"),
        "if the server serves TLS, reach it at https:// with --tls-ca",
    );

    let output = common::succeed(
        common::python_script("tests/python/evaluator_client.py")
            .args(["--addr", server.addr.trim_start_matches("http://")])
            .arg("--ca")
            .arg(certs.join("ca.pem"))
            .arg("--token-file")
            .arg(&token)
            .args(["--obs-dim", "17"]),
    );
    let reply: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let services: Vec<&str> = reply["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    assert!(services.contains(&"ptn.v1.Evaluator"), "{services:?}");
    assert!(!services.contains(&"ptn.v1.Learner"), "{services:?}");
    assert_eq!(
        (reply["rows"].as_u64(), reply["cols"].as_u64()),
        (Some(1), Some(6))
    );
    let actions = reply["actions"].as_array().unwrap();
    assert!(
        actions.iter().all(|a| a.as_f64().unwrap().is_finite()),
        "{reply}"
    );
    // The JSON request carried the same observation and seed as plain numbers: same actions,
    // answered as plain numbers (the client refuses a reply in bytes).
    let plain = reply["json_actions"].as_array().unwrap();
    assert_eq!(plain.len(), actions.len(), "{reply}");
    for (p, a) in plain.iter().zip(actions) {
        assert!(
            (p.as_f64().unwrap() - a.as_f64().unwrap()).abs() < 1e-6,
            "plain {plain:?} against bytes {actions:?}"
        );
    }
}

/// The Python package (`python/`) computes a zoo policy's mean action with numpy as the
/// evaluator serves it (to 1e-5, on observations far enough out that the normaliser clips), for
/// PPO's, PPN's and PTN's architectures, and its gRPC client gets the evaluator's own answer;
/// its Gymnasium example balances InvertedPendulum with a zoo policy, without our binary, and
/// its query example evaluates a served policy.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_python_package_acts_as_the_evaluator_does() {
    let zoo = common::repo_root().join("results/reproduce/zoo");
    let dir = tempfile::tempdir().unwrap();
    for entry in [
        "Walker2d-v4-ppo-s0",
        "Walker2d-v4-ptn-s0",
        "Swimmer-v4-ppn-s0",
    ] {
        let weights = zoo.join(format!("{entry}.safetensors"));
        let server = Server::start(&["--weights", weights.to_str().unwrap()]);
        let mut client = server.client().await;
        let obs_dim = client
            .status(StatusRequest { protocol: V1 })
            .await
            .unwrap()
            .into_inner()
            .obs_dim as usize;
        let rows = 16;
        let obs: Vec<f64> = (0..rows * obs_dim)
            .map(|i| (i as f64 * 1.37).sin() * if i % 5 == 0 { 40.0 } else { 2.0 })
            .collect();
        let served = client
            .act(ActRequest {
                observations: Some(Matrix::from_f64(rows, obs_dim, &obs)),
                ..act(rows, obs_dim, mean())
            })
            .await
            .unwrap()
            .into_inner()
            .actions
            .unwrap()
            .to_f32();
        let rows_json: Vec<&[f64]> = obs.chunks(obs_dim).collect();
        let path = dir.path().join(format!("{entry}.json"));
        std::fs::write(&path, serde_json::to_string(&rows_json).unwrap()).unwrap();
        let output = common::succeed(
            common::python_script("tests/python/package_check.py")
                .arg("--weights")
                .arg(&weights)
                .arg("--observations")
                .arg(&path)
                .args(["--addr", server.addr.trim_start_matches("http://")]),
        );
        let reply: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        let flat = |key: &str| -> Vec<f64> {
            reply[key]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
                .collect()
        };
        let (numpy, through_client) = (flat("numpy"), flat("client"));
        assert_eq!(numpy.len(), served.len(), "{entry}");
        for (n, s) in numpy.iter().zip(&served) {
            let s = f64::from(*s);
            assert!(
                (n - s).abs() <= 1e-5 * (1.0 + s.abs()),
                "{entry}: numpy {n} against the evaluator's {s}"
            );
        }
        let served: Vec<f64> = served.iter().map(|s| f64::from(*s)).collect();
        assert_eq!(
            through_client, served,
            "{entry}: the Python client's answer"
        );
    }

    let output = common::succeed(
        common::python_script("python/examples/run_in_gymnasium.py")
            .arg(zoo.join("InvertedPendulum-v4-ptn-s0.safetensors"))
            .args(["--episodes", "2"]),
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    let returns: Vec<f64> = stdout
        .lines()
        .filter(|l| l.starts_with("episode "))
        .filter_map(|l| l.split("return ").nth(1)?.split(' ').next()?.parse().ok())
        .collect();
    assert_eq!(returns.len(), 2, "{stdout}");
    assert!(
        returns.iter().all(|r| *r >= 900.0),
        "balanced in Gymnasium: {stdout}"
    );

    let weights = zoo.join("InvertedPendulum-v4-ppo-s0.safetensors");
    let server = Server::start(&["--weights", weights.to_str().unwrap()]);
    let output = common::succeed(
        common::python_script("python/examples/query_evaluator.py")
            .arg(server.addr.trim_start_matches("http://")),
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains("serving InvertedPendulum-v4 (ppo)")
            && stdout.contains("episode 2/2")
            && stdout.contains("mean policy: mean return"),
        "{stdout}"
    );
}

/// `ptn bench limits` prints this machine's limits and every figure beside its own, as a
/// positive ratio (a short run: its numbers mean nothing here).
#[test]
fn the_limits_benchmark_sets_every_figure_beside_its_limit() {
    let output = common::succeed(
        ptn()
            .args(["bench", "limits", "--calls", "20"])
            .current_dir(common::repo_root()),
    );
    let text = String::from_utf8(output.stdout).unwrap();
    for needle in [
        "1600 × 128 × 128",
        "raw mj_step/s",
        "a Status round trip",
        "the limit used below",
        "threads at once",
        "in the median of",
    ] {
        assert!(text.contains(needle), "no {needle:?} in:\n{text}");
    }
    let figures =
        |start: &str| -> Vec<&str> { text.lines().filter(|l| l.starts_with(start)).collect() };
    assert_eq!(figures("Act ").len(), 5, "five Act figures in:\n{text}");
    // Each learner on one thread and, on a machine of several cores, on two.
    let threads = std::thread::available_parallelism().unwrap().get().min(2);
    for learner in ["PTN d=2", "PPO"] {
        assert_eq!(
            figures(&format!("grad step {learner},")).len(),
            threads,
            "{text}"
        );
        assert_eq!(
            figures(&format!("training SPS {learner},")).len(),
            threads,
            "{text}"
        );
        // Two threads' share of one's rate, taken again beside the rows it sets limits for.
        assert_eq!(
            figures(&format!(
                "our kernel on 2 threads at once beside the {learner} rows"
            ))
            .len(),
            threads - 1,
            "{text}"
        );
    }
    for line in [
        figures("Act "),
        figures("grad step "),
        figures("training SPS "),
    ]
    .concat()
    {
        let ratio: f64 = line
            .trim_end_matches('×')
            .split_whitespace()
            .last()
            .unwrap()
            .trim_end_matches('×')
            .parse()
            .unwrap_or_else(|e| panic!("{line}: {e}"));
        assert!(ratio > 0.0 && ratio.is_finite(), "{line}");
    }
    let refused = ptn()
        .args(["bench", "limits", "--weights"])
        .arg(common::repo_root().join("results/reproduce/zoo/Ant-v4-ppo-s0.safetensors"))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    let error = String::from_utf8_lossy(&refused.stderr);
    assert!(error.contains("no tree policy to measure"), "{error}");
}

/// A peer that accepts the connection and never answers ends `ptn eval` at its limit with a
/// message that says so, instead of holding it forever; evaluate (no limit of its own) is
/// let go once reaching the peer has taken its ten seconds.
#[test]
fn eval_gives_up_on_a_peer_that_never_answers() {
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = format!("http://{}", silent.local_addr().unwrap());
    common::fail_saying(
        ptn().args(["eval", "--addr", &addr, "--timeout-ms", "300", "status"]),
        "did not answer in 300 ms (--timeout-ms)",
    );
    let err = common::fail_saying(
        ptn().args(["eval", "--addr", &addr, "evaluate", "--task", "Hopper-v4"]),
        "got no answer",
    );
    assert!(!err.contains("evaluator answered"), "{err}");
    common::fail_saying(
        ptn().args(["eval", "--addr", &addr, "--timeout-ms", "0", "status"]),
        "--timeout-ms",
    );
    drop(silent);
}
