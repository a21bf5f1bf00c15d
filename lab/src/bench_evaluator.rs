//! `Act` latency and throughput of the evaluator over loopback gRPC: the model-free mean
//! policy against the tree policy (d = 2, b = 5, π-Q), at batch 1 and batch 64; beside each,
//! the same query answered by the evaluator's engine in this process (no gRPC, no thread
//! hop), which is what the service costs on top of the arithmetic.

use ptn_process::out;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use ptn_proto::evaluator_client::EvaluatorClient;
use ptn_proto::{ActRequest, Matrix, Protocol, TreeParams, policy};
use ptn_tasks::{Assets, VecEnv};

#[derive(Parser)]
pub struct Args {
    /// Checkpoint file or run folder to serve (PTN or PPN, for the tree policy).
    #[arg(long, default_value = "results/Hopper-v4-ptn-d2-s0-1M")]
    weights: PathBuf,
    /// Calls per measurement.
    #[arg(long, default_value_t = 2000)]
    calls: usize,
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

pub fn run(args: Args) -> Result<()> {
    // The server on its own workers, as `ptn evaluator` runs; the client on one thread of
    // its own, as a client process would be, so that neither waits for the other's workers.
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let listener = server_runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let addr = listener.local_addr()?;
    // The evaluator's own defaults, as `ptn evaluator --weights` serves.
    let server_args = <ptn_evaluator::Args as clap::Parser>::try_parse_from([
        "evaluator".as_ref(),
        "--listen".as_ref(),
        addr.to_string().as_ref(),
        "--weights".as_ref(),
        args.weights.as_os_str(),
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
    let client_runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    client_runtime.block_on(async move {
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
        let status = client
            .status(ptn_proto::StatusRequest {
                protocol: Protocol::V1 as i32,
            })
            .await?
            .into_inner();
        // The floor under every Act: a Status call does no work beyond gRPC itself.
        let mut round_trips = Vec::with_capacity(args.calls);
        for _ in 0..args.calls {
            let t = Instant::now();
            client
                .status(ptn_proto::StatusRequest {
                    protocol: Protocol::V1 as i32,
                })
                .await?;
            round_trips.push(t.elapsed());
        }
        round_trips.sort();
        let task: ptn_tasks::TaskId = status
            .task
            .parse()
            .context("served weights name an unknown task")?;
        let envs = VecEnv::new(task, 64, 0, &Assets::locate()?)?;
        let obs_dim = envs.obs_dim();
        out!(
            "Act over loopback gRPC, {} (version {}), {} calls each, one client in series",
            task,
            status.weights_version,
            args.calls
        )?;
        out!(
            "Status round trip (gRPC alone): p50 {:.3} ms, p99 {:.3} ms",
            percentile(&round_trips, 0.5),
            percentile(&round_trips, 0.99)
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
        let engine = ptn_evaluator::engine::Engine::new(Default::default());
        ptn_evaluator::engine::load(&engine, &args.weights)?;
        let tree = policy::Kind::Tree(TreeParams {
            depth: 2,
            branches: 5,
            lambda: 0.95,
            delta: 0.0,
            backup: ptn_proto::Backup::PiQ as i32,
        });
        let mut p50 = std::collections::HashMap::new();
        for batch in [1usize, 64] {
            let observations = Matrix::from_f64(batch, obs_dim, &envs.obs()[..batch * obs_dim]);
            for (name, kind) in [
                ("mean", policy::Kind::Mean(Default::default())),
                ("tree d=2 b=5 π-Q", tree),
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
                let mut latencies = Vec::with_capacity(args.calls);
                let started = Instant::now();
                for _ in 0..args.calls {
                    let t = Instant::now();
                    client.act(request.clone()).await?;
                    latencies.push(t.elapsed());
                }
                let seconds = started.elapsed().as_secs_f64();
                latencies.sort();
                let median = percentile(&latencies, 0.5);
                let local = ptn_evaluator::service::parse_policy(request.policy.as_ref())
                    .map_err(|e| anyhow::anyhow!("{}", e.message()))?;
                let obs = &envs.obs()[..batch * obs_dim];
                let never = std::sync::atomic::AtomicBool::new(false);
                let mut in_process = Vec::with_capacity(args.calls);
                for _ in 0..args.calls {
                    let t = Instant::now();
                    engine
                        .act(obs, obs_dim, local, 0, &never)
                        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
                    in_process.push(t.elapsed());
                }
                in_process.sort();
                p50.insert((name, batch), median);
                out!(
                    "{:<22} {:>6} {:>10.3} {:>10.3} {:>10.0} {:>12.0} {:>14.3}",
                    name,
                    batch,
                    median,
                    percentile(&latencies, 0.99),
                    args.calls as f64 / seconds,
                    (args.calls * batch) as f64 / seconds,
                    percentile(&in_process, 0.5)
                )?;
            }
        }
        for batch in [1usize, 64] {
            out!(
                "planning cost at batch {batch}: tree p50 / mean p50 = {:.2}×",
                p50[&("tree d=2 b=5 π-Q", batch)] / p50[&("mean", batch)]
            )?;
        }
        Ok::<(), anyhow::Error>(())
    })?;
    let _ = stop.send(());
    server_runtime.block_on(server)??;
    Ok(())
}
