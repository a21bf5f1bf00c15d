//! Wires the learner: the gRPC server (learner service with the token check, health,
//! reflection) on a background runtime, and the trainer learning from what actors send.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use ptn_model::Config;
use ptn_proto::learner_server::LearnerServer;
use ptn_train::trainer::SegmentSource;
use ptn_train::{IterationReport, Trainer};
use ptn_transport::TokenCheck;
use tonic::transport::server::TcpIncoming;

use crate::service::LearnerService;
use crate::source::{Mode, RemoteSource, Shared};

/// How the learner serves its actors.
#[derive(Clone, Debug)]
pub struct Options {
    pub listen: SocketAddr,
    pub mode: Mode,
    /// Synchronous mode: how long an actor waits for the next version before collecting more
    /// with the old one (when peers are missing).
    pub sync_wait_ms: u32,
    pub token: Option<String>,
    pub max_message_mib: usize,
    /// Also serve the same-host shared-memory data plane (iceoryx2).
    pub shm: bool,
    /// Serve the counters in the Prometheus text format on this address (`GET /metrics`).
    pub metrics_listen: Option<SocketAddr>,
    /// How long a registration lasts without a segment or heartbeat.
    pub lease: std::time::Duration,
    pub tls: ptn_transport::tls::ServerTls,
}

/// Empty polls of the shared-memory data plane answered with a yield before its receiver
/// rests a millisecond at a time: segments streaming in back to back are taken at once, and
/// an idle learner costs next to nothing.
const EAGER_POLLS: u32 = 200;

/// Receives segments from the shared-memory data plane on its own thread, checks them like
/// gRPC uploads and queues them, until `stop` is set. Once `shared` closes they are dropped,
/// but still taken: an actor's send waits while its segments fill the learner's buffer, and
/// one left waiting when the learner exits would wait for good instead of hearing that the
/// run is finished.
fn spawn_shm_receiver(
    ports: Arc<ptn_transport::shm::LearnerPorts>,
    shared: Arc<Shared>,
    mut expect: ptn_transport::Expect,
    stop: Arc<AtomicBool>,
) {
    std::thread::spawn(move || {
        let mut idle = 0;
        while !stop.load(Ordering::Acquire) {
            expect.newest_version = shared.version();
            // Checked where it lies; the segment keeps reading the sample until it drops.
            match ports.receive_segment(&expect) {
                Ok(Some(decoded)) => {
                    idle = 0;
                    match decoded {
                        Ok((tag, segment)) => match shared.admit(tag, segment.num_envs, None) {
                            Ok(()) => {
                                shared.offer_blocking(segment);
                            }
                            Err(refusal) => {
                                tracing::warn!("shared-memory segment refused: {refusal}");
                            }
                        },
                        Err(reason) => {
                            shared.reject();
                            tracing::warn!("shared-memory segment rejected: {reason}");
                        }
                    }
                }
                Ok(None) if idle < EAGER_POLLS => {
                    idle += 1;
                    std::thread::yield_now();
                }
                Ok(None) => {
                    // Idle: let actors that joined since get the current weights, then rest briefly.
                    if let Err(err) = ports.update_connections() {
                        tracing::warn!("shared-memory weights: {err}");
                    }
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                Err(err) => {
                    tracing::error!("shared-memory receive failed: {err}");
                    std::thread::sleep(std::time::Duration::from_millis(100));
                }
            }
        }
    });
}

/// Keeps serving after the last iteration until every live actor has heard through its
/// heartbeat that the run is finished (so it exits 0 instead of retrying a learner that is
/// gone), for at most three heartbeat intervals.
fn tell_actors_the_run_is_finished(shared: &Shared) {
    let grace = 3 * crate::service::heartbeat_interval(shared.registry.lease());
    let until = std::time::Instant::now() + grace;
    while shared.registry.untold() > 0 && std::time::Instant::now() < until {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let untold = shared.registry.untold();
    if untold > 0 {
        tracing::warn!(
            untold,
            "actors not told that the run is finished within {grace:?}"
        );
    }
}

/// A learner bound to its addresses, with the queue its trainer will drain, before it serves:
/// the trainer is built around [`Bound::source`] first, and its settings say what to accept.
/// What can fail at start (a taken address, an unreadable TLS file) fails here, before the
/// trainer makes a run folder.
pub struct Bound {
    runtime: tokio::runtime::Runtime,
    listener: tokio::net::TcpListener,
    metrics: Option<tokio::net::TcpListener>,
    builder: tonic::transport::Server,
    shared: Arc<Shared>,
    shm: Option<Arc<ptn_transport::shm::LearnerPorts>>,
    shm_key: String,
}

/// A learner serving: the gRPC server (learner service with the token check, health,
/// reflection), the shared-memory receiver and the metrics endpoint, all feeding one queue.
pub struct Serving {
    runtime: tokio::runtime::Runtime,
    server: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    pub shared: Arc<Shared>,
    /// The address the server is bound to.
    pub local: SocketAddr,
    /// Key of the shared-memory data plane ("" when not served).
    pub shm_key: String,
    /// Ends the shared-memory receiver, which drains until the learner stops serving.
    shm_stop: Arc<AtomicBool>,
}

impl Bound {
    pub fn new(opts: &Options) -> Result<Bound> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()?;
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(opts.listen))
            .with_context(|| format!("binding {}", opts.listen))?;
        let metrics = match opts.metrics_listen {
            Some(addr) => Some(
                runtime
                    .block_on(tokio::net::TcpListener::bind(addr))
                    .with_context(|| format!("binding the metrics address {addr}"))?,
            ),
            None => None,
        };
        let builder = opts.tls.server().map_err(anyhow::Error::msg)?;
        let shared = Shared::new(opts.mode, usize::MAX, opts.lease);
        let shm_key = format!("{}-{}", std::process::id(), listener.local_addr()?.port());
        let shm = if opts.shm {
            Some(Arc::new(
                ptn_transport::shm::LearnerPorts::create(&shm_key).map_err(anyhow::Error::msg)?,
            ))
        } else {
            None
        };
        Ok(Bound {
            runtime,
            listener,
            metrics,
            builder,
            shared,
            shm,
            shm_key,
        })
    }

    /// The trainer's view of the queue.
    pub fn source(&self) -> RemoteSource {
        RemoteSource {
            shared: self.shared.clone(),
            shm: self.shm.clone(),
        }
    }

    /// Starts serving actors the run `cfg` describes, with `act_dim` actions.
    pub fn serve(self, opts: &Options, cfg: &Config, act_dim: usize) -> Result<Serving> {
        let Bound {
            runtime,
            listener,
            metrics,
            mut builder,
            shared,
            shm,
            shm_key,
        } = self;
        let local = listener.local_addr()?;
        if let Some(warning) = ptn_transport::unguarded("learner", local, opts.token.as_deref()) {
            tracing::warn!("{warning}");
        }
        // Back-pressure: uploads wait while two iterations' worth of samples are queued, so
        // actors never run far ahead of the learner (their data would only go stale).
        shared.set_max_pending(2 * cfg.steps_per_iteration);
        let mut service =
            LearnerService::new(cfg.clone(), shared.clone(), act_dim, opts.sync_wait_ms);
        let limit = opts.max_message_mib << 20;
        service.max_message_bytes = limit as u64;
        let shm_stop = Arc::new(AtomicBool::new(false));
        let shm_key = match shm {
            Some(ports) => {
                service.shm_key = shm_key.clone();
                spawn_shm_receiver(ports, shared.clone(), service.expect(), shm_stop.clone());
                shm_key
            }
            None => String::new(),
        };
        if let Some(metrics) = metrics {
            tracing::info!(addr = %metrics.local_addr()?, "metrics on /metrics");
            let board = service.board();
            runtime.spawn(ptn_metrics::serve(
                metrics,
                Arc::new(move || board.metrics()),
            ));
        }
        let check = TokenCheck::new(opts.token.clone());
        let learner = LearnerServer::new(service)
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit);
        let learner =
            tonic::service::interceptor::InterceptedService::new(learner, move |r| check.check(r));
        let (health, health_service) = tonic_health::server::health_reporter();
        let reflection = ptn_proto::reflection("ptn.v1.Learner")?;
        let server = runtime.spawn(async move {
            health.set_serving::<LearnerServer<LearnerService>>().await;
            builder
                .add_routes(reflection)
                .add_service(health_service)
                .add_service(learner)
                .serve_with_incoming(TcpIncoming::from(listener).with_nodelay(Some(true)))
                .await
        });
        tracing::info!(%local, mode = ?opts.mode, "learner serving");
        Ok(Serving {
            runtime,
            server,
            shared,
            local,
            shm_key,
            shm_stop,
        })
    }
}

impl Serving {
    /// Stops taking segments; a run that reached its end (`finished`) first tells its actors.
    pub fn close(self, finished: bool) -> Result<()> {
        let shared = &self.shared;
        if finished {
            shared.finish();
        }
        shared.close();
        if finished {
            tell_actors_the_run_is_finished(shared);
        }
        self.shm_stop.store(true, Ordering::Release);
        let c = &shared.counters;
        tracing::info!(
            accepted = c.accepted.load(Ordering::Relaxed),
            dropped_stale = c.dropped_stale.load(Ordering::Relaxed),
            rejected = c.rejected.load(Ordering::Relaxed),
            replayed = c.replayed.load(Ordering::Relaxed),
            lost = c.lost.load(Ordering::Relaxed),
            "segments received over the run"
        );
        // Actors hold their weights and upload streams open for good, so the server is not
        // drained gracefully: it stops with the runtime, and actors see the connection go.
        if self.server.is_finished() {
            self.runtime
                .block_on(self.server)
                .context("learner server task")?
                .context("learner server")?;
        }
        self.runtime
            .shutdown_timeout(std::time::Duration::from_millis(500));
        Ok(())
    }
}

/// Serves actors on `opts.listen` while the trainer that `make` builds around the network
/// source trains to its end; `listening` hears the bound address first (to start actors).
pub fn train_distributed(
    opts: &Options,
    make: impl FnOnce(Box<dyn SegmentSource>) -> Result<Trainer>,
    listening: impl FnOnce(SocketAddr) -> Result<()>,
    mut report: impl FnMut(&IterationReport),
) -> Result<Trainer> {
    let bound = Bound::new(opts)?;
    let mut trainer = make(Box::new(bound.source()))?;
    let act_dim = trainer.act_dim();
    let serving = bound.serve(opts, &trainer.cfg, act_dim)?;
    let shared = serving.shared.clone();
    let trained = listening(serving.local).and_then(|()| {
        trainer.train(|r| {
            shared.counters.set_sps(r.sps);
            report(r)
        })
    });
    serving.close(trained.is_ok())?;
    trained?;
    Ok(trainer)
}
