//! `Act` latency and throughput of the evaluator over loopback gRPC: the model-free mean
//! policy against the tree policy (d = 2, b = 5, π-Q), at batch 1 and batch 64; beside each,
//! the same query answered by the evaluator's engine in this process (no gRPC, no thread
//! hop), and a `Status` round trip, the gRPC floor under every call.

use ptn_process::out;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use ptn_proto::evaluator_client::EvaluatorClient;
use ptn_proto::{ActRequest, Matrix, Protocol, TreeParams, policy};
use ptn_tasks::{Assets, TaskId, VecEnv};

#[derive(Parser)]
pub struct Args {
    /// Checkpoint file or run folder to serve (PTN or PPN, for the tree policy).
    #[arg(long, default_value = "results/Hopper-v4-ptn-d2-s0-1M")]
    pub weights: PathBuf,
    /// Calls per measurement.
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(10..))]
    pub calls: u64,
}

/// The tree policy measured: the paper's test policy.
pub const TREE: &str = "tree d=2 b=5 π-Q";

/// One policy at one batch size.
pub struct Row {
    pub policy: &'static str,
    pub batch: usize,
    /// Over gRPC, in milliseconds.
    pub p50: f64,
    pub p99: f64,
    pub calls_per_second: f64,
    /// The engine's own answer in this process, in milliseconds.
    pub engine_p50: f64,
}

pub struct Measured {
    pub task: TaskId,
    pub version: u64,
    /// `Status` round trip over gRPC, p50 and p99 in milliseconds.
    pub round_trip: (f64, f64),
    pub rows: Vec<Row>,
}

impl Measured {
    pub fn row(&self, policy: &str, batch: usize) -> &Row {
        self.rows
            .iter()
            .find(|r| r.policy == policy && r.batch == batch)
            .expect("measured")
    }
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

pub fn run(args: Args) -> Result<()> {
    let measured = measure(&args.weights, args.calls as usize)?;
    out!(
        "Act over loopback gRPC, {} (version {}), {} calls each, one client in series",
        measured.task,
        measured.version,
        args.calls
    )?;
    out!(
        "Status round trip (gRPC alone): p50 {:.3} ms, p99 {:.3} ms",
        measured.round_trip.0,
        measured.round_trip.1
    )?;
    out!(
        "{:<22} {:>6} {:>10} {:>10} {:>10} {:>12} {:>14}",
        "policy",
        "batch",
        "p50 ms",
        "p99 ms",
        "calls/s",
        "obs/s",
        "engine p50 ms"
    )?;
    for row in &measured.rows {
        out!(
            "{:<22} {:>6} {:>10.3} {:>10.3} {:>10.0} {:>12.0} {:>14.3}",
            row.policy,
            row.batch,
            row.p50,
            row.p99,
            row.calls_per_second,
            row.calls_per_second * row.batch as f64,
            row.engine_p50
        )?;
    }
    for batch in [1usize, 64] {
        out!(
            "planning cost at batch {batch}: tree p50 / mean p50 = {:.2}×",
            measured.row(TREE, batch).p50 / measured.row("mean", batch).p50
        )?;
    }
    Ok(())
}

/// Serves `weights` in this process as `ptn evaluator --weights` does and measures `calls`
/// calls of each kind.
pub fn measure(weights: &Path, calls: usize) -> Result<Measured> {
    // The server on its own workers, as `ptn evaluator` runs; the client on one thread of
    // its own, as a client process would be, so that neither waits for the other's workers.
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let listener = server_runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let addr = listener.local_addr()?;
    // The evaluator's own defaults.
    let server_args = <ptn_evaluator::Args as clap::Parser>::try_parse_from([
        "evaluator".as_ref(),
        "--listen".as_ref(),
        addr.to_string().as_ref(),
        "--weights".as_ref(),
        weights.as_os_str(),
    ])?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = server_runtime.spawn(ptn_evaluator::serve_on(
        listener,
        server_args,
        async {
            let _ = stopped.await;
        },
        |_| (),
    ));
    let engine = ptn_evaluator::engine::Engine::new(Default::default());
    ptn_evaluator::engine::load(&engine, weights)?;
    let client_runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let measured = client_runtime.block_on(async move {
        // The served evaluator takes PTN_TOKEN from the environment, as `ptn evaluator`
        // does; the client sends the same one.
        let token = ptn_transport::load_token(None).map_err(anyhow::Error::msg)?;
        let auth = ptn_transport::BearerToken::new(token).map_err(anyhow::Error::msg)?;
        let channel = loop {
            match tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?
                .connect()
                .await
            {
                Ok(c) => break c,
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            }
        };
        let mut client = EvaluatorClient::with_interceptor(channel, auth);
        let status_request = || ptn_proto::StatusRequest {
            protocol: Protocol::V1 as i32,
        };
        let status = client.status(status_request()).await?.into_inner();
        let mut round_trips = Vec::with_capacity(calls);
        for _ in 0..calls {
            let t = Instant::now();
            client.status(status_request()).await?;
            round_trips.push(t.elapsed());
        }
        round_trips.sort();
        let task: TaskId = status
            .task
            .parse()
            .context("served weights name an unknown task")?;
        let envs = VecEnv::new(task, 64, 0, &Assets::locate()?)?;
        let obs_dim = envs.obs_dim();
        let tree = policy::Kind::Tree(TreeParams {
            depth: 2,
            branches: 5,
            lambda: 0.95,
            delta: 0.0,
            backup: ptn_proto::Backup::PiQ as i32,
        });
        let mut rows = Vec::new();
        for batch in [1usize, 64] {
            let obs = &envs.obs()[..batch * obs_dim];
            let observations = Matrix::from_f64(batch, obs_dim, obs);
            for (name, kind) in [
                ("mean", policy::Kind::Mean(Default::default())),
                (TREE, tree),
            ] {
                let request = ActRequest {
                    protocol: Protocol::V1 as i32,
                    observations: Some(observations.clone()),
                    policy: Some(ptn_proto::Policy { kind: Some(kind) }),
                    seed: 0,
                    plain_values: false,
                };
                for _ in 0..50 {
                    client.act(request.clone()).await?; // warm-up
                }
                let mut latencies = Vec::with_capacity(calls);
                let started = Instant::now();
                for _ in 0..calls {
                    let t = Instant::now();
                    client.act(request.clone()).await?;
                    latencies.push(t.elapsed());
                }
                let seconds = started.elapsed().as_secs_f64();
                latencies.sort();
                let local = ptn_evaluator::service::parse_policy(request.policy.as_ref())
                    .map_err(|e| anyhow::anyhow!("{}", e.message()))?;
                let never = std::sync::atomic::AtomicBool::new(false);
                let mut in_process = Vec::with_capacity(calls);
                for _ in 0..calls {
                    let t = Instant::now();
                    engine
                        .act(obs, obs_dim, local, 0, &never)
                        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
                    in_process.push(t.elapsed());
                }
                in_process.sort();
                rows.push(Row {
                    policy: name,
                    batch,
                    p50: percentile(&latencies, 0.5),
                    p99: percentile(&latencies, 0.99),
                    calls_per_second: calls as f64 / seconds,
                    engine_p50: percentile(&in_process, 0.5),
                });
            }
        }
        Ok::<_, anyhow::Error>(Measured {
            task,
            version: status.weights_version,
            round_trip: (
                percentile(&round_trips, 0.5),
                percentile(&round_trips, 0.99),
            ),
            rows,
        })
    })?;
    // The client's connection lives on its runtime, which runs only inside `block_on`: dropped
    // now, it closes the socket; left open, the server's graceful stop waits on it for seconds.
    drop(client_runtime);
    let _ = stop.send(());
    server_runtime.block_on(server)??;
    Ok(measured)
}
