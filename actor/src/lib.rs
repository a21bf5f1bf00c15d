//! The actor: registers with the learner, follows its weights stream, steps N environments
//! with the behaviour policy and streams segments of T steps, each tagged with the weights
//! version that produced it. Connection losses (a learner restart) are retried with back-off;
//! `pace` decides when the next segment is collected.

mod pace;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use clap::Parser;
use ptn_model::Config;
use ptn_model::checkpoint;
use ptn_proto::learner_client::LearnerClient;
use ptn_proto::{LearnerStatusRequest, Protocol, RegisterRequest, WatchWeightsRequest};
use ptn_sample::Collector;
use ptn_transport::{BearerToken, encode_segment};
use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::pace::Pacer;

#[derive(Parser, Clone, Debug)]
pub struct Args {
    /// The learner's address.
    #[arg(long, default_value = "http://127.0.0.1:50051", value_parser = ptn_transport::parse_http_url)]
    pub learner: String,
    /// Environments this actor steps together.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=ptn_transport::MAX_ACTOR_ENVS as i64))]
    pub num_envs: u32,
    /// A name for the logs (default: host name and process id).
    #[arg(long)]
    pub actor_id: Option<String>,
    /// File holding the shared secret (else PTN_TOKEN, else none).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Largest message accepted from the learner, in MiB.
    #[arg(long, default_value_t = 64)]
    pub max_message_mib: usize,
    /// Data plane: grpc (any host) or shm (iceoryx2 shared memory, on the learner's host).
    #[arg(long, default_value = "grpc", value_parser = ["grpc", "shm"])]
    pub transport: String,
}

type Client = LearnerClient<InterceptedService<Channel, BearerToken>>;

/// Runs until the process is stopped: connects, works, and reconnects with back-off.
pub async fn run(args: Args) -> Result<()> {
    let token = ptn_transport::load_token(args.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let auth = BearerToken::new(token).map_err(|e| anyhow!(e))?;
    let actor_id = args.actor_id.clone().unwrap_or_else(default_actor_id);
    let mut backoff = Duration::from_millis(200);
    loop {
        match session(&args, &actor_id, auth.clone()).await {
            Ok(()) => backoff = Duration::from_millis(200),
            Err(err) => {
                if let Some(refused) = err.downcast_ref::<Refused>() {
                    return Err(anyhow!("{refused}"));
                }
                if let Some(status) = err.downcast_ref::<tonic::Status>()
                    && status.code() == tonic::Code::Unauthenticated
                {
                    return Err(anyhow!(
                        "the learner refused this actor: {}",
                        status.message()
                    ));
                }
                tracing::warn!(%actor_id, "learner connection lost ({err:#}); retrying in {backoff:?}");
            }
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

/// A registration the learner refused for a reason that retrying cannot change.
#[derive(Debug)]
struct Refused(tonic::Status);

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the learner refused to register this actor ({:?}): {}",
            self.0.code(),
            self.0.message()
        )
    }
}

impl std::error::Error for Refused {}

/// `<host>-<pid>`: unique across containers too, where every actor may be process 1.
fn default_actor_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .unwrap_or_default();
    let host = if host.is_empty() {
        "actor".into()
    } else {
        host
    };
    format!("{host}-{}", std::process::id())
}

/// The version a weights blob carries in its metadata.
fn weights_version(contents: &ptn_model::checkpoint::Contents) -> Result<u64> {
    contents
        .meta("weights_version")?
        .parse()
        .context("weights_version is not a number")
}

/// The shared-memory data plane: weights and segments through iceoryx2, polled with short
/// sleeps (never a bare spin), on this blocking thread, until `stop` is set.
fn shm_session(
    key: &str,
    cfg: &Config,
    steps: usize,
    sync_wait: Duration,
    stop: &AtomicBool,
) -> Result<()> {
    let ports = ptn_transport::shm::ActorPorts::open(key).map_err(|e| anyhow!(e))?;
    let mut collector = Collector::new(cfg, cfg.seed, ptn_sample::action_noise_seed(cfg.seed))?;
    let mut current: Option<u64> = None;
    let mut pacer = Pacer::new(sync_wait);
    // Adopts the newest weights waiting, if newer; says whether it did.
    let adopt =
        |collector: &mut Collector, current: &mut Option<u64>, pacer: &mut Pacer| -> Result<bool> {
            let Some(bytes) = ports.latest_weights().map_err(|e| anyhow!(e))? else {
                return Ok(false);
            };
            let contents = checkpoint::from_bytes(&bytes, "published weights")?;
            let version = weights_version(&contents)?;
            if *current == Some(version) {
                return Ok(false);
            }
            collector.set_weights(version, &contents)?;
            *current = Some(version);
            pacer.adopted(version, Instant::now());
            Ok(true)
        };
    while !stop.load(Ordering::Relaxed) {
        adopt(&mut collector, &mut current, &mut pacer)?;
        if current.is_none() {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        let wait = pacer.wait();
        if !wait.is_zero() {
            let deadline = Instant::now() + wait;
            while !adopt(&mut collector, &mut current, &mut pacer)? {
                if Instant::now() >= deadline {
                    pacer.timed_out();
                    break;
                }
                if stop.load(Ordering::Relaxed) {
                    return Ok(());
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            continue;
        }
        let segment = collector.collect(steps)?;
        ports
            .send_segment(&segment, cfg.env)
            .map_err(|e| anyhow!(e))?;
        pacer.sent();
    }
    Ok(())
}

/// Resolves once the learner stops answering `Status` (two misses in a row, half a second
/// apart): shared memory alone cannot tell a live learner from a dead one.
async fn learner_lost(mut client: Client, protocol: i32) {
    let mut misses = 0;
    while misses < 2 {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let request = LearnerStatusRequest { protocol };
        misses = match client.status(request).await {
            Ok(_) => 0,
            Err(_) => misses + 1,
        };
    }
}

/// One connection's worth of work.
async fn session(args: &Args, actor_id: &str, auth: BearerToken) -> Result<()> {
    let channel = Channel::from_shared(args.learner.clone())?
        .tcp_nodelay(true)
        .connect()
        .await?;
    let limit = args.max_message_mib << 20;
    let mut client: Client = LearnerClient::with_interceptor(channel, auth)
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let protocol = Protocol::V1 as i32;
    let reply = client
        .register(RegisterRequest {
            protocol,
            actor_id: actor_id.to_owned(),
            num_envs: args.num_envs,
        })
        .await
        .map_err(|status| match status.code() {
            tonic::Code::InvalidArgument
            | tonic::Code::FailedPrecondition
            | tonic::Code::PermissionDenied => anyhow::Error::new(Refused(status)),
            _ => status.into(),
        })?
        .into_inner();
    let cfg: Config = toml::from_str(&reply.config_toml).context("the learner's configuration")?;
    let steps = reply.segment_steps as usize;
    let sync_wait = Duration::from_millis(reply.sync_wait_ms as u64);
    tracing::info!(%actor_id, task = %cfg.env, envs = args.num_envs, steps, transport = %args.transport, "registered");
    if args.transport == "shm" {
        if reply.shm_key.is_empty() {
            return Err(anyhow!(
                "the learner serves no shared-memory data plane; use --transport grpc"
            ));
        }
        let key = reply.shm_key.clone();
        let stop = Arc::new(AtomicBool::new(false));
        let mut work = tokio::task::spawn_blocking({
            let stop = stop.clone();
            move || shm_session(&key, &cfg, steps, sync_wait, &stop)
        });
        return tokio::select! {
            done = &mut work => done?,
            () = learner_lost(client.clone(), protocol) => {
                stop.store(true, Ordering::Relaxed);
                work.await??;
                Err(anyhow!("the learner stopped answering"))
            }
        };
    }

    // Weights arrive on their own stream; the latest is kept in a watch channel.
    let (latest_tx, mut latest) = watch::channel(None::<ptn_proto::Weights>);
    let mut weights_stream = client
        .watch_weights(WatchWeightsRequest { protocol })
        .await?
        .into_inner();
    let watcher = tokio::spawn(async move {
        while let Ok(Some(w)) = weights_stream.message().await {
            if latest_tx.send(Some(w)).is_err() {
                break;
            }
        }
    });
    let (segments_tx, segments_rx) = tokio::sync::mpsc::channel(2);
    let mut upload_client = client.clone();
    let upload = tokio::spawn(async move {
        upload_client
            .upload_segments(tokio_stream::wrappers::ReceiverStream::new(segments_rx))
            .await
    });

    let seed = cfg.seed;
    let mut collector = tokio::task::spawn_blocking({
        let cfg = cfg.clone();
        move || Collector::new(&cfg, seed, ptn_sample::action_noise_seed(seed))
    })
    .await??;
    let mut current = 0u64;
    let mut have_weights = false;
    let mut pacer = Pacer::new(sync_wait);
    let result: Result<()> = async {
        loop {
            // Adopt the newest weights between segments.
            let newest = latest.borrow_and_update().clone();
            if let Some(w) = newest
                && (!have_weights || w.version != current)
            {
                let contents = checkpoint::from_bytes(&w.safetensors, "published weights")?;
                collector.set_weights(w.version, &contents)?;
                current = w.version;
                have_weights = true;
                pacer.adopted(current, Instant::now());
            }
            if !have_weights {
                latest
                    .changed()
                    .await
                    .map_err(|_| anyhow!("weights stream ended"))?;
                continue;
            }
            let wait = pacer.wait();
            if !wait.is_zero() {
                let newer = tokio::time::timeout(wait, async {
                    while latest
                        .borrow()
                        .as_ref()
                        .is_some_and(|w| w.version == current)
                    {
                        if latest.changed().await.is_err() {
                            return false;
                        }
                    }
                    true
                })
                .await;
                match newer {
                    Ok(true) => {}
                    Ok(false) => return Err(anyhow!("weights stream ended")),
                    Err(_) => pacer.timed_out(),
                }
                continue;
            }
            let (back, segment) = tokio::task::spawn_blocking(move || {
                let segment = collector.collect(steps);
                (collector, segment)
            })
            .await?;
            collector = back;
            let message = encode_segment(&segment?, actor_id, cfg.env);
            if segments_tx.send(message).await.is_err() {
                break;
            }
            pacer.sent();
        }
        Ok(())
    }
    .await;
    drop(segments_tx);
    watcher.abort();
    match upload.await? {
        Ok(_) => result,
        Err(status) => Err(status.into()),
    }
}
