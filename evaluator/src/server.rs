//! Wires the evaluator: weights source, limits, the gRPC server with health and reflection.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use ptn_proto::evaluator_server::EvaluatorServer;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;

use crate::engine::{self, Engine, Limits};
use crate::service::EvaluatorService;

#[derive(Parser, Clone, Debug)]
pub struct Args {
    /// Address to serve gRPC on (port 0 picks a free one; the chosen address is printed).
    #[arg(long, default_value = "127.0.0.1:50052", value_parser = ptn_transport::parse_listen)]
    pub listen: SocketAddr,
    /// A checkpoint file, or a run folder whose latest checkpoint is used.
    #[arg(long, required_unless_present = "learner", conflicts_with = "learner")]
    pub weights: Option<PathBuf>,
    /// Follow a learner's published weights over gRPC instead (e.g. http://127.0.0.1:50051,
    /// or https://learner:50051 with --tls-ca).
    #[arg(long, value_parser = ptn_transport::parse_url)]
    pub learner: Option<String>,
    /// File holding the shared secret (else PTN_TOKEN, else none): required of every Act,
    /// Evaluate and Status call, and sent to the learner it follows.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Keep following the run folder (or file) and load each new checkpoint it publishes.
    #[arg(long)]
    pub follow: bool,
    /// How often to look for new weights when following, in milliseconds [default: 1000].
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub poll_ms: Option<u64>,
    /// Most observations in one Act.
    #[arg(long, default_value_t = Limits::default().max_rows,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub max_rows: usize,
    /// Most leaves (branches^depth) in one observation's tree.
    #[arg(long, default_value_t = Limits::default().max_leaves as u64,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub max_leaves: u64,
    /// Most episodes in one Evaluate.
    #[arg(long, default_value_t = Limits::default().max_episodes,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_episodes: u32,
    /// Evaluations running at once.
    #[arg(long, default_value_t = Limits::default().max_jobs,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_jobs: u32,
    /// Tree leaves (rows × branches^depth; rows for the model-free policies) being planned
    /// across all Act calls at once; a call that would go past it is refused with
    /// RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = Limits::default().max_leaves_in_flight as u64,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub max_leaves_in_flight: u64,
    /// Seconds an Evaluate stream waits for its client to read the next message; a client
    /// that reads nothing for longer is taken to be gone and its evaluation is stopped.
    #[arg(long, default_value_t = Limits::default().reader_patience.as_secs(),
          value_parser = clap::value_parser!(u64).range(1..))]
    pub reader_patience_s: u64,
    /// Largest request accepted, in MiB.
    #[arg(long, default_value_t = 64, value_parser = ptn_transport::parse_message_mib)]
    pub max_message_mib: usize,
    /// Serve the counters in the Prometheus text format on this address (`GET /metrics`).
    #[arg(long, value_parser = ptn_transport::parse_listen)]
    pub metrics_listen: Option<SocketAddr>,
    #[command(flatten)]
    pub tls: ptn_transport::tls::ServerTls,
    #[command(flatten)]
    pub learner_tls: ptn_transport::tls::ClientTls,
}

/// Binds `args.listen`, prints the address once the weights source is set up, and serves
/// until `shutdown` completes.
pub async fn serve(
    args: Args,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<()> {
    let listener = TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("binding {}", args.listen))?;
    serve_on(listener, args, shutdown, |addr| {
        // A closed stdout must not stop the server.
        let _ = ptn_process::out!("evaluator listening on {addr}");
    })
    .await
}

/// Serves on an already bound listener until `shutdown` completes; `ready` is told its
/// address once everything that can fail at start-up (a `--weights` file that does not load,
/// the metrics address) has succeeded.
pub async fn serve_on(
    listener: TcpListener,
    args: Args,
    shutdown: impl std::future::Future<Output = ()> + Send,
    ready: impl FnOnce(SocketAddr),
) -> Result<()> {
    let limits = Limits {
        max_rows: args.max_rows,
        max_leaves: args.max_leaves as u128,
        max_episodes: args.max_episodes,
        max_jobs: args.max_jobs,
        max_leaves_in_flight: args.max_leaves_in_flight as u128,
        reader_patience: Duration::from_secs(args.reader_patience_s),
        ..Limits::default()
    };
    if args.learner.is_none()
        && let Some(flag) = args.learner_tls.first_given()
    {
        anyhow::bail!(
            "{flag} applies to the link to a learner (--learner); an evaluator of --weights has none"
        );
    }
    // Flags of one weights source given with another would be ignored in silence.
    if args.learner.is_some() && args.follow {
        anyhow::bail!(
            "--follow watches a --weights run folder; --learner streams every version the \
             learner publishes already"
        );
    }
    if !args.follow && args.poll_ms.is_some() {
        anyhow::bail!("--poll-ms is how often --follow looks for new weights; give --follow too");
    }
    let token =
        ptn_transport::load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
    if let Some(warning) =
        ptn_transport::unguarded("evaluator", listener.local_addr()?, token.as_deref())
    {
        tracing::warn!("{warning}");
    }
    let builder = args.tls.server().map_err(anyhow::Error::msg)?;
    let engine = Arc::new(Engine::new(limits));
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_not_serving::<EvaluatorServer<EvaluatorService>>()
        .await;

    let source = match (&args.learner, &args.weights) {
        (Some(url), _) => {
            let auth =
                ptn_transport::BearerToken::new(token.clone()).map_err(anyhow::Error::msg)?;
            let endpoint = args
                .learner_tls
                .endpoint(url, auth.is_set())
                .map_err(anyhow::Error::msg)?;
            tokio::spawn(engine::follow_learner(engine.clone(), endpoint, auth));
            url.clone()
        }
        (None, Some(path)) if args.follow => {
            tokio::spawn(engine::follow(
                engine.clone(),
                path.clone(),
                Duration::from_millis(args.poll_ms.unwrap_or(1000)),
            ));
            path.display().to_string()
        }
        (None, Some(path)) => {
            let (c, p) = (engine.clone(), path.clone());
            tokio::task::spawn_blocking(move || engine::load(&c, &p))
                .await?
                .with_context(|| format!("loading weights from {}", path.display()))?;
            path.display().to_string()
        }
        (None, None) => anyhow::bail!("give --weights or --learner"),
    };
    // Report SERVING once weights are in (at once unless following a run with none yet).
    {
        let (engine, health) = (engine.clone(), health.clone());
        tokio::spawn(async move {
            while engine.current().is_err() {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            health
                .set_serving::<EvaluatorServer<EvaluatorService>>()
                .await;
        });
    }

    if let Some(addr) = args.metrics_listen {
        let metrics = TcpListener::bind(addr)
            .await
            .with_context(|| format!("binding the metrics address {addr}"))?;
        tracing::info!(addr = %metrics.local_addr()?, "metrics on /metrics");
        let engine = engine.clone();
        tokio::spawn(ptn_metrics::serve(
            metrics,
            Arc::new(move || engine.metrics()),
        ));
    }
    let reflection = ptn_proto::reflection("ptn.v1.Evaluator")?;
    let limit = args.max_message_mib << 20;
    let evaluator = EvaluatorServer::new(EvaluatorService::new(engine))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    // Health and reflection stay open, as on the learner.
    let check = ptn_transport::TokenCheck::new(token);
    let evaluator =
        tonic::service::interceptor::InterceptedService::new(evaluator, move |r| check.check(r));

    let local = listener.local_addr()?;
    tracing::info!(%local, weights = %source, follow = args.follow, "evaluator serving");
    ready(local);
    let mut builder = builder;
    builder
        .add_routes(reflection)
        .add_service(health_service)
        .add_service(evaluator)
        // Small replies must not wait on Nagle's algorithm and delayed ACKs (tens of ms).
        .serve_with_incoming_shutdown(
            TcpIncoming::from(listener).with_nodelay(Some(true)),
            shutdown,
        )
        .await?;
    tracing::info!("evaluator stopped");
    Ok(())
}
