//! The gRPC face of the learner: registration, segment upload, the weights stream, status.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use ptn_model::Config;
use ptn_proto::learner_server::Learner;
use ptn_proto::{
    HeartbeatRequest, HeartbeatResponse, LearnerStatusRequest, LearnerStatusResponse,
    RegisterRequest, RegisterResponse, Segment, UploadSummary, WatchWeightsRequest, Weights,
    check_protocol,
};
use ptn_transport::{Expect, check_actor_id, decode_segment, segment_tag};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::registry::Refusal;
use crate::source::{Mode, Offer, Shared};

pub struct LearnerService {
    pub cfg: Config,
    pub shared: Arc<Shared>,
    pub act_dim: usize,
    /// Most environments one actor may run.
    pub max_envs: usize,
    pub sync_wait_ms: u32,
    /// Key of the shared-memory data plane ("" when not served).
    pub shm_key: String,
    /// The largest message the server decodes, against which registrations are checked;
    /// `u64::MAX` (nothing checked) until the server sets it.
    pub max_message_bytes: u64,
    /// Actors registered so far (each gets the next index).
    registered: AtomicU64,
}

impl LearnerService {
    pub fn new(cfg: Config, shared: Arc<Shared>, act_dim: usize, sync_wait_ms: u32) -> Self {
        LearnerService {
            shm_key: String::new(),
            max_envs: ptn_segment::MAX_COLLECTOR_ENVS,
            max_message_bytes: u64::MAX,
            cfg,
            shared,
            act_dim,
            sync_wait_ms,
            registered: AtomicU64::new(0),
        }
    }
}

impl LearnerService {
    /// What every arriving segment must match now.
    pub fn expect(&self) -> Expect {
        Expect {
            task: self.cfg.env,
            obs_dim: self.cfg.env.obs_dim(),
            act_dim: self.act_dim,
            steps: self.cfg.horizon(),
            max_envs: self.max_envs,
            newest_version: self.shared.version(),
        }
    }
}

/// Logs the end of an upload stream (the actor stopped, went away or sent a bad segment)
/// with the actor's name once a segment has given it.
struct StreamEnd(Option<String>);

impl Drop for StreamEnd {
    fn drop(&mut self) {
        if let Some(actor) = &self.0 {
            tracing::info!(%actor, "actor's upload stream ended");
        }
    }
}

/// An admitted segment on its way into the queue, held while the queue is full. An upload
/// cut off while holding one (the actor went away) drops it here, counted as dropped, so that
/// every admitted segment still ends in exactly one count.
struct Held<'a> {
    shared: &'a Shared,
    segment: Option<ptn_segment::Segment>,
    /// Counted among the uploads held now.
    waiting: bool,
}

impl<'a> Held<'a> {
    fn new(shared: &'a Shared, segment: ptn_segment::Segment) -> Held<'a> {
        Held {
            shared,
            segment: Some(segment),
            waiting: false,
        }
    }

    fn offer(&mut self) -> Offer {
        self.shared
            .offer(self.segment.take().expect("a held segment to offer"))
    }

    /// Keeps the segment the full queue gave back, to offer again.
    fn keep(&mut self, segment: ptn_segment::Segment) {
        self.segment = Some(segment);
        if !self.waiting {
            self.waiting = true;
            self.shared.counters.held.fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl Drop for Held<'_> {
    fn drop(&mut self) {
        // Counted as dropped before it stops counting as held, so that no reading of the
        // two finds it in neither.
        if self.segment.is_some() {
            self.shared
                .counters
                .dropped_stale
                .fetch_add(1, Ordering::SeqCst);
        }
        if self.waiting {
            self.shared.counters.held.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

/// What is lost to an actor of `envs` environments when the run's iterations cannot take all
/// of its segments: an iteration learns from `num_envs` environments' worth of segments, so
/// the rest of a wider one is dropped at once (synchronous mode) or once it outlives
/// `--max-staleness`.
fn wider_than_the_run(cfg: &Config, mode: Mode, envs: usize) -> Option<String> {
    let (run, n, each) = (cfg.num_envs, cfg.steps_per_iteration, cfg.horizon());
    let (usable, lost) = match mode {
        Mode::Sync => (
            run,
            "drops the rest of each of its segments as stale".to_owned(),
        ),
        Mode::Async { max_staleness } => {
            let iterations = (max_staleness as usize).saturating_add(1);
            let lost = format!(
                "drops what is left of each of its segments after {iterations} iterations \
                 (--max-staleness {max_staleness})"
            );
            (run.saturating_mul(iterations), lost)
        }
    };
    (envs > usable).then(|| {
        format!(
            "the actor steps {envs} environments, more than the run takes: an iteration learns \
             from {n} steps, {each} from each of num_envs = {run} environments, and {lost}; an \
             actor of --num-envs {usable} or fewer wastes none, and so does a run whose \
             num_envs counts all its actors' environments"
        )
    })
}

/// The share of the message limit an actor is advised to fill with its segments' fixed
/// part: finished-episode records come on top, up to 8 % more on InvertedPendulum-v4 early in
/// training.
const ADVISED_SHARE: f64 = 0.8;

/// Why an actor of `envs` environments cannot send its segments over gRPC: at least
/// [`ptn_transport::least_segment_bytes`] each, past a message limit of `limit` bytes.
pub fn past_the_message_limit(cfg: &Config, envs: usize, limit: u64) -> Option<String> {
    let least = |envs| ptn_transport::least_segment_bytes(cfg.env, cfg.horizon(), envs);
    let bytes = least(envs);
    (bytes > limit).then(|| {
        let fewer_steps = "the run may take fewer steps an environment \
                           (steps_per_iteration / num_envs)";
        let advised = (limit as f64 * ADVISED_SHARE) as u64;
        let remedy = match (1..envs).rev().find(|&e| least(e) <= advised) {
            Some(fitting) => format!(
                "an actor of this run may step about {fitting} environments (more actors \
                 with fewer each), or {fewer_steps}"
            ),
            None => format!("not even one environment fits: {fewer_steps}"),
        };
        let mib = |b: u64| b as f64 / f64::from(1 << 20);
        let environments = if envs == 1 {
            "environment"
        } else {
            "environments"
        };
        format!(
            "num_envs: segments of {envs} {environments} × {} steps of {} take at least \
             {:.2} MiB on the wire, past the learner's {:.0} MiB message limit; {remedy}",
            cfg.horizon(),
            cfg.env,
            mib(bytes),
            mib(limit)
        )
    })
}

/// How a registry refusal reaches the actor.
fn refusal_status(refusal: Refusal) -> Status {
    match refusal {
        Refusal::Unregistered(m) => Status::failed_precondition(m),
        Refusal::Replay(m) => Status::already_exists(m),
        Refusal::Mismatch(m) => Status::invalid_argument(m),
    }
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<Weights, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> Result<Response<RegisterResponse>, Status> {
        let req = request.into_inner();
        check_protocol(req.protocol)?;
        check_actor_id(&req.actor_id).map_err(Status::invalid_argument)?;
        if req.num_envs == 0 || req.num_envs as usize > self.max_envs {
            return Err(Status::invalid_argument(format!(
                "num_envs must lie in 1..={}, got {}",
                self.max_envs, req.num_envs
            )));
        }
        // Shared memory's segments do not travel as gRPC messages.
        if !req.shared_memory {
            let envs = req.num_envs as usize;
            if let Some(reason) = past_the_message_limit(&self.cfg, envs, self.max_message_bytes) {
                return Err(Status::invalid_argument(reason));
            }
        }
        if self.shared.is_finished() {
            // An actor that lost its registration near the end (a missed heartbeat) comes
            // back to hear this and stops, as a heartbeat would have told it.
            return Ok(Response::new(RegisterResponse {
                run_finished: true,
                ..Default::default()
            }));
        }
        let registry = &self.shared.registry;
        let registration_id = registry
            .register(&req.actor_id, req.num_envs)
            .ok_or_else(|| {
                Status::resource_exhausted(format!(
                    "{} actors are registered, the most one learner keeps",
                    crate::registry::MAX_REGISTRATIONS
                ))
            })?;
        let index = self.registered.fetch_add(1, Ordering::Relaxed);
        // The actor learns the run's settings, with its own index as the seed offset.
        let mut cfg = self.cfg.clone();
        cfg.num_envs = req.num_envs as usize;
        cfg.seed = cfg.seed.wrapping_add(index.wrapping_mul(10_007));
        tracing::info!(actor = %req.actor_id, index, envs = req.num_envs, registration = registration_id, "actor registered");
        if let Some(waste) = wider_than_the_run(&self.cfg, self.shared.mode, req.num_envs as usize)
        {
            tracing::warn!(actor = %req.actor_id, "{waste}");
        }
        let lease = registry.lease();
        Ok(Response::new(RegisterResponse {
            config_toml: cfg.to_toml(),
            segment_steps: self.cfg.horizon() as u32,
            weights_version: self.shared.version(),
            sync_wait_ms: if self.shared.mode == Mode::Sync {
                self.sync_wait_ms
            } else {
                0
            },
            shm_key: self.shm_key.clone(),
            registration_id,
            lease_ms: lease.as_millis() as u32,
            heartbeat_ms: heartbeat_interval(lease).as_millis() as u32,
            run_finished: false,
        }))
    }

    async fn heartbeat(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> Result<Response<HeartbeatResponse>, Status> {
        let req = request.into_inner();
        check_protocol(req.protocol)?;
        self.shared
            .registry
            .renew(req.registration_id)
            .map_err(refusal_status)?;
        let run_finished = self.shared.is_finished();
        if run_finished {
            self.shared.registry.told(req.registration_id);
        }
        Ok(Response::new(HeartbeatResponse {
            run_finished,
            weights_version: self.shared.version(),
        }))
    }

    async fn upload_segments(
        &self,
        request: Request<Streaming<Segment>>,
    ) -> Result<Response<UploadSummary>, Status> {
        let mut stream = request.into_inner();
        let mut end = StreamEnd(None);
        let (mut queued, mut stale) = (0u64, 0u64);
        while let Some(message) = stream.next().await {
            let message = message.inspect_err(|status| {
                if ptn_proto::codec::is_the_senders_fault(status) {
                    self.shared.reject();
                    tracing::warn!("segment rejected: {}", status.message());
                }
            })?;
            if let Err(reason) = check_actor_id(&message.actor_id) {
                self.shared.reject();
                tracing::warn!("segment rejected: {reason}");
                return Err(Status::invalid_argument(reason));
            }
            if end.0.is_none() {
                end.0 = Some(message.actor_id.clone());
            }
            let segment = match decode_segment(&message, &self.expect()) {
                Ok(segment) => segment,
                Err(reason) => {
                    self.shared.reject();
                    tracing::warn!(actor = %message.actor_id, "segment rejected: {reason}");
                    return Err(Status::invalid_argument(reason));
                }
            };
            if let Err(refusal) = self.shared.admit(
                segment_tag(&message),
                segment.num_envs,
                Some(&message.actor_id),
            ) {
                tracing::warn!(actor = %message.actor_id, "segment refused: {refusal}");
                return Err(refusal_status(refusal));
            }
            // A full queue holds the upload (and so the actor) until the trainer catches up.
            let mut held = Held::new(&self.shared, segment);
            loop {
                // Listening before the offer, so a batch taken right after it is not missed.
                let room = self.shared.room.notified();
                tokio::pin!(room);
                room.as_mut().enable();
                match held.offer() {
                    Offer::Queued => queued += 1,
                    Offer::Stale => stale += 1,
                    Offer::Full(back) => {
                        held.keep(*back);
                        let _ =
                            tokio::time::timeout(std::time::Duration::from_millis(100), room).await;
                        continue;
                    }
                    // A finished run ends the stream as a success that says so: the actor
                    // stops instead of retrying a learner about to go.
                    Offer::Closed if self.shared.is_finished() => {
                        return Ok(Response::new(UploadSummary {
                            queued,
                            dropped_stale: stale,
                            run_finished: true,
                        }));
                    }
                    Offer::Closed => {
                        return Err(Status::unavailable("the learner has stopped training"));
                    }
                }
                break;
            }
        }
        Ok(Response::new(UploadSummary {
            queued,
            dropped_stale: stale,
            run_finished: false,
        }))
    }

    type WatchWeightsStream = WeightsStream;

    async fn watch_weights(
        &self,
        request: Request<WatchWeightsRequest>,
    ) -> Result<Response<Self::WatchWeightsStream>, Status> {
        check_protocol(request.into_inner().protocol)?;
        let receiver = self.shared.weights.subscribe();
        let stream = tokio_stream::wrappers::WatchStream::new(receiver).filter_map(|w| {
            w.map(|w| {
                Ok(Weights {
                    version: w.0,
                    safetensors: w.1.clone(),
                })
            })
        });
        Ok(Response::new(Box::pin(stream) as WeightsStream))
    }

    async fn status(
        &self,
        request: Request<LearnerStatusRequest>,
    ) -> Result<Response<LearnerStatusResponse>, Status> {
        check_protocol(request.into_inner().protocol)?;
        Ok(Response::new(self.board().status()))
    }
}

/// How often actors renew their lease: ten times per lease, so that a few lost heartbeats
/// on a bad link do not cost an actor its registration.
pub fn heartbeat_interval(lease: std::time::Duration) -> std::time::Duration {
    lease / 10
}

/// What `Status` and the metrics endpoint report, readable apart from the service.
#[derive(Clone)]
pub struct StatusBoard {
    shared: Arc<Shared>,
    steps_per_iteration: u64,
    task: &'static str,
}

impl LearnerService {
    pub fn board(&self) -> StatusBoard {
        StatusBoard {
            shared: self.shared.clone(),
            steps_per_iteration: self.cfg.steps_per_iteration as u64,
            task: self.cfg.env.name(),
        }
    }
}

impl StatusBoard {
    pub fn status(&self) -> LearnerStatusResponse {
        let c = &self.shared.counters;
        LearnerStatusResponse {
            weights_version: self.shared.version(),
            global_step: self.shared.version() * self.steps_per_iteration,
            segments_accepted: c.accepted.load(Ordering::Relaxed),
            segments_rejected: c.rejected.load(Ordering::Relaxed),
            segments_dropped_stale: c.dropped_stale.load(Ordering::Relaxed),
            segments_lost: c.lost.load(Ordering::Relaxed),
            segments_replayed: c.replayed.load(Ordering::Relaxed),
            segments_queued: self.shared.queued() as u64,
            run_finished: self.shared.is_finished(),
            actors_connected: self.shared.registry.live_count() as u32,
            mode: match self.shared.mode {
                Mode::Sync => "sync".into(),
                Mode::Async { max_staleness } => format!("async (max staleness {max_staleness})"),
            },
            task: self.task.into(),
        }
    }

    /// The same counters in the Prometheus text format.
    pub fn metrics(&self) -> String {
        let s = self.status();
        ptn_metrics::Exposition::new()
            .gauge(
                "ptn_learner_weights_version",
                "Newest published weights version (training iteration).",
                s.weights_version as f64,
            )
            .counter(
                "ptn_learner_env_steps_total",
                "Environment steps learned from.",
                s.global_step as f64,
            )
            .gauge(
                "ptn_learner_steps_per_second",
                "Environment steps per second over the last iteration.",
                self.shared.counters.sps(),
            )
            .counter(
                "ptn_learner_segments_accepted_total",
                "Segments learned from.",
                s.segments_accepted as f64,
            )
            .counter(
                "ptn_learner_segments_rejected_total",
                "Segments refused: malformed, unregistered or replayed.",
                s.segments_rejected as f64,
            )
            .counter(
                "ptn_learner_segments_replayed_total",
                "Of the refused segments, replays of a sequence number already seen.",
                s.segments_replayed as f64,
            )
            .counter(
                "ptn_learner_segments_dropped_stale_total",
                "Segments dropped unused: too old for the mode, queued when the run ended, or held \
                 for a full queue when their upload was cut off.",
                s.segments_dropped_stale as f64,
            )
            .counter(
                "ptn_learner_segments_lost_total",
                "Segments that gaps in the actors' sequence numbers show never arrived.",
                s.segments_lost as f64,
            )
            .gauge(
                "ptn_learner_segments_queued",
                "Segments waiting to be learned from.",
                s.segments_queued as f64,
            )
            .gauge(
                "ptn_learner_uploads_held",
                "Uploads waiting for room in the full queue (back-pressure on their actors).",
                self.shared.counters.held.load(Ordering::Relaxed) as f64,
            )
            .gauge(
                "ptn_learner_actors_connected",
                "Registered actors whose lease is live.",
                s.actors_connected as f64,
            )
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use ptn_proto::Protocol;
    use ptn_proto::learner_client::LearnerClient;
    use ptn_proto::learner_server::LearnerServer;
    use ptn_transport::{Tag, encode_segment};

    use super::*;
    use crate::source::tests::zeros;

    /// Polls `done` until it holds, failing after 10 s with `what`.
    async fn until(what: &str, done: impl Fn() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while !done() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    #[test]
    fn an_actor_whose_segments_cannot_fit_a_message_is_told_how_many_environments_do() {
        // Hopper: 66 bytes a sample at least, 2048 steps an environment, 135 212 bytes.
        let cfg = Config::default();
        assert_eq!(past_the_message_limit(&cfg, 7, 1 << 20), None);
        let refusal = past_the_message_limit(&cfg, 8, 1 << 20).expect("8 do not fit 1 MiB");
        // Advised with room for episode records: 6 × 135 212 bytes fill 77 % of 1 MiB.
        assert!(
            refusal.contains(
                "segments of 8 environments × 2048 steps of Hopper-v4 take at least 1.03 MiB"
            ) && refusal.contains("may step about 6 environments"),
            "{refusal}"
        );
        let refusal = past_the_message_limit(&cfg, 1, 1 << 16).expect("nothing fits 64 kB");
        assert!(
            refusal.contains("segments of 1 environment ×")
                && refusal.contains("not even one environment fits"),
            "{refusal}"
        );
    }

    #[test]
    fn an_actor_is_warned_about_only_when_the_run_cannot_take_its_segments() {
        let cfg = Config::load(None, &["num_envs=2".into()]).unwrap();
        let warned = |mode, envs| wider_than_the_run(&cfg, mode, envs).is_some();
        assert!(!warned(Mode::Sync, 2) && warned(Mode::Sync, 3));
        let async_1 = Mode::Async { max_staleness: 1 };
        assert!(!warned(async_1, 4) && warned(async_1, 5));
        let said = wider_than_the_run(&cfg, async_1, 5).unwrap();
        assert!(
            said.contains("1024 from each of num_envs = 2 environments")
                && said.contains("after 2 iterations (--max-staleness 1)")
                && said.contains("--num-envs 4 or fewer"),
            "{said}"
        );
    }

    /// With room for one segment and no trainer taking it, the second segment of an upload
    /// is held; the upload is then cut off (the actor went away) and the held segment, which
    /// was admitted, counts as dropped.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_upload_cut_off_while_held_counts_its_segment_as_dropped() {
        let cfg = Config::load(None, &[]).unwrap();
        let act_dim = cfg.env.act_dim();
        let shared = Shared::new(Mode::Sync, 1, crate::registry::DEFAULT_LEASE);
        let service = LearnerService::new(cfg.clone(), shared.clone(), act_dim, 0);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(LearnerServer::new(service))
                .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)),
        );
        let mut client = LearnerClient::connect(url).await.unwrap();
        let registration = client
            .register(RegisterRequest {
                protocol: Protocol::V1 as i32,
                actor_id: "held".into(),
                num_envs: 1,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner()
            .registration_id;
        let messages: Vec<_> = (1..=2)
            .map(|sequence| {
                let tag = Tag {
                    registration,
                    sequence,
                };
                let segment = zeros(0, cfg.horizon(), cfg.env.obs_dim(), act_dim);
                encode_segment(&segment, "held", cfg.env, tag)
            })
            .collect();
        // The stream stays open after its two segments, as an actor's does.
        let upload = tokio::spawn(async move {
            let stream = tokio_stream::iter(messages).chain(tokio_stream::pending());
            client.upload_segments(stream).await
        });
        let c = &shared.counters;
        until("the second segment held", || {
            c.held.load(Ordering::Relaxed) == 1
        })
        .await;
        assert_eq!(shared.queued(), 1, "the first segment is queued");

        upload.abort();
        until("the cut-off upload's segment counted as dropped", || {
            c.dropped_stale.load(Ordering::SeqCst) == 1
        })
        .await;
        assert_eq!(c.held.load(Ordering::SeqCst), 0, "no upload is held now");
        assert_eq!(shared.queued(), 1, "the queued segment is untouched");
        assert_eq!(c.rejected.load(Ordering::Relaxed), 0);
    }
}
