//! The learner's segment source: a queue that the gRPC service fills with checked segments
//! from any number of actors, and that the trainer drains one iteration at a time.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use anyhow::Result;
use ptn_model::checkpoint::{self, Contents};
use ptn_segment::Segment;
use ptn_train::trainer::SegmentSource;
use ptn_transport::Tag;
use tokio::sync::watch;

use crate::registry::{Refusal, Registry};

/// Which segments an iteration may learn from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    /// The paper's algorithm: iteration v uses only steps produced by weights v.
    Sync,
    /// Segments up to `max_staleness` versions old, with their behaviour log-probs in the ratio.
    Async { max_staleness: u64 },
}

/// Published weights: (version, safetensors bytes).
pub type Published = Arc<(u64, tonic::codegen::Bytes)>;

#[derive(Default)]
struct Queue {
    segments: VecDeque<Segment>,
    samples: usize,
    /// The version the trainer learns at next (the newest published).
    version: u64,
}

/// Counters the service reports. A segment that arrives ends as exactly one of accepted
/// (taken into an iteration's batch), rejected (malformed, unregistered or a replay: the
/// replays are also counted apart) or dropped as stale (too old when its turn came, still
/// queued when the run ended, offered after it ended, or held for a full queue when its
/// upload was cut off); `lost` counts segments that a gap in a registration's sequence
/// numbers shows never arrived.
#[derive(Default)]
pub struct Counters {
    pub accepted: AtomicU64,
    pub rejected: AtomicU64,
    pub replayed: AtomicU64,
    pub dropped_stale: AtomicU64,
    pub lost: AtomicU64,
    /// gRPC uploads waiting for room in the full queue now.
    pub held: AtomicU64,
    /// Steps per second of the last iteration, as f64 bits.
    sps_bits: AtomicU64,
}

impl Counters {
    pub fn set_sps(&self, sps: f64) {
        self.sps_bits.store(sps.to_bits(), Ordering::Relaxed);
    }

    pub fn sps(&self) -> f64 {
        f64::from_bits(self.sps_bits.load(Ordering::Relaxed))
    }
}

pub struct Shared {
    pub mode: Mode,
    queue: Mutex<Queue>,
    arrived: Condvar,
    /// Woken when the trainer takes a batch or the queue closes: room for held uploads.
    taken: Condvar,
    /// The same, for uploads waiting on the async runtime.
    pub room: tokio::sync::Notify,
    pub weights: watch::Sender<Option<Published>>,
    pub counters: Counters,
    /// Samples held at most; beyond that uploads wait (back-pressure on the actors' streams).
    max_pending: std::sync::atomic::AtomicUsize,
    /// Set when the trainer is done: offers are refused and waits end.
    closed: AtomicBool,
    /// Set when the run reached its last step (not when it was stopped): actors are told.
    finished: AtomicBool,
    pub registry: Registry,
}

/// Whether the queue took a segment.
pub enum Offer {
    /// Queued, to be learned from or dropped as stale later.
    Queued,
    /// Too old for the learner's mode; counted and dropped.
    Stale,
    /// The queue is full: the segment comes back, for the sender to offer again later.
    Full(Box<Segment>),
    /// The trainer is done; nothing more is taken.
    Closed,
}

impl Shared {
    pub fn new(mode: Mode, max_pending: usize, lease: Duration) -> Arc<Shared> {
        let shared = Arc::new(Shared {
            mode,
            queue: Mutex::new(Queue::default()),
            arrived: Condvar::new(),
            taken: Condvar::new(),
            room: tokio::sync::Notify::new(),
            weights: watch::channel(None).0,
            counters: Counters::default(),
            max_pending: max_pending.into(),
            closed: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            registry: Registry::new(lease),
        });
        // The learner's own clock, so that a stretch in which the whole process did not run
        // is not charged to the actors' leases; it ends with the last reference.
        let clock = Arc::downgrade(&shared);
        std::thread::Builder::new()
            .name("lease-clock".into())
            .spawn(move || {
                while let Some(shared) = clock.upgrade() {
                    shared.registry.tick();
                    drop(shared);
                    std::thread::sleep(crate::registry::TICK);
                }
            })
            .expect("spawning the lease clock thread");
        shared
    }

    /// Marks the run as finished: from now on heartbeats tell actors to stop.
    pub fn finish(&self) {
        self.finished.store(true, Ordering::Release);
    }

    pub fn is_finished(&self) -> bool {
        self.finished.load(Ordering::Acquire)
    }

    /// Admits a checked segment of `tag`'s registration with `num_envs` environments (and
    /// the actor id it names, where it names one), or counts and returns the refusal; gaps in
    /// the sequence are counted as lost.
    pub fn admit(&self, tag: Tag, num_envs: usize, actor_id: Option<&str>) -> Result<(), Refusal> {
        let c = &self.counters;
        match self
            .registry
            .admit(tag.registration, tag.sequence, num_envs as u32, actor_id)
        {
            Ok(lost) => {
                c.lost.fetch_add(lost, Ordering::Relaxed);
                Ok(())
            }
            Err(refusal) => {
                c.rejected.fetch_add(1, Ordering::Relaxed);
                if matches!(refusal, Refusal::Replay(_)) {
                    c.replayed.fetch_add(1, Ordering::Relaxed);
                }
                Err(refusal)
            }
        }
    }

    /// Segments queued now (not yet accepted or dropped).
    pub fn queued(&self) -> usize {
        self.queue.lock().expect("queue lock").segments.len()
    }

    /// Ends the queue: what it holds is dropped (releasing shared-memory samples to the
    /// receiver, which hands them back as they cool), later offers are refused, and every
    /// wait for segments returns.
    pub fn close(&self) {
        let mut q = self.queue.lock().expect("queue lock");
        self.closed.store(true, Ordering::Release);
        // Never learned from: they count as dropped.
        self.counters
            .dropped_stale
            .fetch_add(q.segments.len() as u64, Ordering::Relaxed);
        q.segments.clear();
        q.samples = 0;
        self.arrived.notify_all();
        self.made_room();
    }

    fn made_room(&self) {
        self.taken.notify_all();
        self.room.notify_waiters();
    }

    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::Acquire)
    }

    fn acceptable(&self, segment_version: u64, version: u64) -> bool {
        match self.mode {
            Mode::Sync => segment_version == version,
            Mode::Async { max_staleness } => {
                version.saturating_sub(segment_version) <= max_staleness
            }
        }
    }

    /// The newest published version (segments may not claim a newer one).
    pub fn version(&self) -> u64 {
        self.queue.lock().expect("queue lock").version
    }

    /// Offers `segment`, waiting while the queue is full (back-pressure on the sender)
    /// until the trainer takes a batch.
    pub fn offer_blocking(&self, mut segment: Segment) -> Offer {
        let mut q = self.queue.lock().expect("queue lock");
        loop {
            match self.offer_locked(&mut q, segment) {
                Offer::Full(back) => {
                    segment = *back;
                    q = self
                        .taken
                        .wait_timeout(q, std::time::Duration::from_millis(100))
                        .expect("queue lock")
                        .0;
                }
                done => return done,
            }
        }
    }

    pub fn offer(&self, segment: Segment) -> Offer {
        self.offer_locked(&mut self.queue.lock().expect("queue lock"), segment)
    }

    fn offer_locked(&self, q: &mut Queue, segment: Segment) -> Offer {
        if self.is_closed() {
            // Admitted but too late for any batch: dropped, and counted, as the segments
            // still queued at the end are.
            self.counters.dropped_stale.fetch_add(1, Ordering::Relaxed);
            return Offer::Closed;
        }
        if !self.acceptable(segment.weights_version, q.version) {
            self.counters.dropped_stale.fetch_add(1, Ordering::Relaxed);
            return Offer::Stale;
        }
        if q.samples >= self.max_pending.load(Ordering::Relaxed) {
            return Offer::Full(Box::new(segment));
        }
        q.samples += segment.samples();
        q.segments.push_back(segment);
        self.arrived.notify_all();
        Offer::Queued
    }

    pub fn set_max_pending(&self, samples: usize) {
        self.max_pending.store(samples, Ordering::Relaxed);
    }

    pub fn reject(&self) {
        self.counters.rejected.fetch_add(1, Ordering::Relaxed);
    }
}

/// The trainer's view of the shared queue.
pub struct RemoteSource {
    pub shared: Arc<Shared>,
    /// The shared-memory data plane, when served.
    pub shm: Option<Arc<ptn_transport::shm::LearnerPorts>>,
}

impl SegmentSource for RemoteSource {
    fn next_batch(&mut self, version: u64, samples: usize) -> Result<Vec<Segment>> {
        let shared = &self.shared;
        let mut q = shared.queue.lock().expect("queue lock");
        loop {
            // Drop what this iteration may no longer learn from.
            let before = q.segments.len();
            q.segments
                .retain(|s| shared.acceptable(s.weights_version, version));
            let dropped = before - q.segments.len();
            shared
                .counters
                .dropped_stale
                .fetch_add(dropped as u64, Ordering::Relaxed);
            q.samples = q.segments.iter().map(Segment::samples).sum();
            if q.samples >= samples {
                let mut batch = Vec::new();
                let mut taken = 0;
                let mut accepted = 0;
                while taken < samples {
                    let mut s = q.segments.pop_front().expect("enough samples queued");
                    let envs = (samples - taken).div_ceil(s.steps);
                    if envs < s.num_envs {
                        // Exactly n steps: the environments that fill the batch. The rest
                        // is surplus of this version in synchronous mode; asynchronously it
                        // waits for the next iteration (the segment counts once, when its
                        // last part is taken or dropped).
                        if shared.mode == Mode::Sync {
                            accepted += 1;
                        } else {
                            q.segments.push_front(s.envs(envs..s.num_envs));
                        }
                        s = s.envs(0..envs);
                    } else {
                        accepted += 1;
                    }
                    taken += s.samples();
                    batch.push(s);
                }
                q.samples -= taken;
                shared.made_room();
                shared
                    .counters
                    .accepted
                    .fetch_add(accepted, Ordering::Relaxed);
                if shared.mode == Mode::Sync {
                    // Exactly n steps of weights v: the surplus of this version is stale now.
                    let surplus = q.segments.len() as u64;
                    shared
                        .counters
                        .dropped_stale
                        .fetch_add(surplus, Ordering::Relaxed);
                    q.segments.clear();
                    q.samples = 0;
                }
                return Ok(batch);
            }
            if ptn_model::stop::requested() {
                return Err(ptn_model::stop::Stopped.into());
            }
            if shared.is_closed() {
                anyhow::bail!("the segment queue is closed");
            }
            q = shared
                .arrived
                .wait_timeout(q, std::time::Duration::from_millis(200))
                .expect("queue lock")
                .0;
        }
    }

    fn publish(&mut self, version: u64, weights: &Contents) -> Result<()> {
        let mut weights = weights.clone();
        weights
            .metadata
            .insert("weights_version".into(), version.to_string());
        let bytes = checkpoint::to_bytes(&weights)?;
        if let Some(shm) = &self.shm {
            shm.publish_weights(&bytes).map_err(anyhow::Error::msg)?;
        }
        self.shared.queue.lock().expect("queue lock").version = version;
        self.shared
            .weights
            .send_replace(Some(Arc::new((version, bytes.into()))));
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use ptn_segment::normalize::RunningMeanStd;

    use super::*;

    /// A segment of zeros from one environment, `steps` long, of weights `version`.
    pub(crate) fn zeros(version: u64, steps: usize, obs_dim: usize, act_dim: usize) -> Segment {
        Segment {
            weights_version: version,
            num_envs: 1,
            steps,
            obs_dim,
            act_dim,
            obs: vec![0.0; steps * obs_dim].into(),
            actions: vec![0.0; steps * act_dim].into(),
            log_probs: vec![0.0; steps].into(),
            rewards: vec![0.0; steps].into(),
            terminated: vec![false; steps],
            truncated: vec![false; steps],
            truncated_obs: vec![],
            last_obs: vec![0.0; obs_dim].into(),
            obs_stats: RunningMeanStd::new(obs_dim),
            return_stats: RunningMeanStd::new(1),
            episodes: vec![],
        }
    }

    fn segment(version: u64) -> Segment {
        zeros(version, 4, 1, 1)
    }

    /// A queue in `mode` holding at most `max_pending` samples, and the trainer's view of it.
    fn queue(mode: Mode, max_pending: usize) -> (Arc<Shared>, RemoteSource) {
        let shared = Shared::new(mode, max_pending, crate::registry::DEFAULT_LEASE);
        let source = RemoteSource {
            shared: shared.clone(),
            shm: None,
        };
        (shared, source)
    }

    /// Four steps of `envs` environments.
    fn wide(version: u64, envs: usize) -> Segment {
        Segment {
            num_envs: envs,
            steps: 4,
            last_obs: vec![0.0; envs].into(),
            ..zeros(version, 4 * envs, 1, 1)
        }
    }

    fn samples(batch: &[Segment]) -> usize {
        batch.iter().map(Segment::samples).sum()
    }

    #[test]
    fn a_synchronous_iteration_takes_exactly_its_steps_from_a_wider_segment() {
        let (shared, mut source) = queue(Mode::Sync, usize::MAX);
        assert!(matches!(shared.offer(segment(0)), Offer::Queued));
        assert!(matches!(shared.offer(wide(0, 3)), Offer::Queued));
        let batch = source.next_batch(0, 8).unwrap();
        assert_eq!(samples(&batch), 8, "n steps, not 4 + 12");
        assert_eq!(batch[1].num_envs, 1);
        let c = &shared.counters;
        assert_eq!(
            (
                c.accepted.load(Ordering::Relaxed),
                c.dropped_stale.load(Ordering::Relaxed),
                shared.queued()
            ),
            (2, 0, 0),
            "the cut segment counts as accepted; its other environments are not kept"
        );
    }

    #[test]
    fn an_asynchronous_iteration_leaves_a_wider_segments_rest_for_the_next() {
        let (shared, mut source) = queue(Mode::Async { max_staleness: 1 }, usize::MAX);
        assert!(matches!(shared.offer(wide(0, 3)), Offer::Queued));
        assert_eq!(samples(&source.next_batch(0, 8).unwrap()), 8);
        let accepted = || shared.counters.accepted.load(Ordering::Relaxed);
        assert_eq!((accepted(), shared.queued()), (0, 1), "its last part waits");
        assert!(matches!(shared.offer(segment(0)), Offer::Queued));
        let batch = source.next_batch(1, 8).unwrap();
        assert_eq!(batch.iter().map(|s| s.num_envs).collect::<Vec<_>>(), [1, 1]);
        assert_eq!(accepted(), 2, "each segment once");
    }

    #[test]
    fn closing_drops_the_queue_refuses_offers_and_ends_waits() {
        let (shared, mut source) = queue(Mode::Sync, usize::MAX);
        assert!(matches!(shared.offer(segment(0)), Offer::Queued));
        assert_eq!(
            shared.counters.accepted.load(Ordering::Relaxed),
            0,
            "queued, not learned from"
        );
        assert_eq!(source.next_batch(0, 4).unwrap().len(), 1);
        assert_eq!(
            shared.counters.accepted.load(Ordering::Relaxed),
            1,
            "taken into a batch"
        );
        assert!(matches!(shared.offer(segment(0)), Offer::Queued));
        let waiting = std::thread::spawn(move || source.next_batch(0, 1000));
        std::thread::sleep(std::time::Duration::from_millis(50));
        shared.close();
        let err = waiting.join().unwrap().unwrap_err();
        assert!(err.to_string().contains("closed"), "{err}");
        assert_eq!(
            shared.queue.lock().unwrap().segments.len(),
            0,
            "queue dropped"
        );
        assert!(matches!(shared.offer(segment(0)), Offer::Closed));
        assert!(matches!(shared.offer_blocking(segment(0)), Offer::Closed));
        let c = &shared.counters;
        assert_eq!(
            (
                c.accepted.load(Ordering::Relaxed),
                c.dropped_stale.load(Ordering::Relaxed)
            ),
            (1, 3),
            "the segment left in the queue at the end counts as dropped, once, and so does \
             each offered after the end"
        );
    }

    #[test]
    fn a_queued_segment_that_goes_stale_is_counted_once_and_never_as_accepted() {
        let (shared, mut source) = queue(Mode::Async { max_staleness: 1 }, usize::MAX);
        shared.queue.lock().unwrap().version = 3;
        assert!(matches!(shared.offer(segment(2)), Offer::Queued));
        assert!(matches!(shared.offer(segment(3)), Offer::Queued));
        assert!(matches!(shared.offer(segment(1)), Offer::Stale));
        // Version 4 learns: the version-2 segment is too old by then.
        assert_eq!(source.next_batch(4, 4).unwrap()[0].weights_version, 3);
        let c = &shared.counters;
        assert_eq!(
            (
                c.accepted.load(Ordering::Relaxed),
                c.dropped_stale.load(Ordering::Relaxed)
            ),
            (1, 2)
        );
    }

    #[test]
    fn a_held_offer_waits_for_room_and_is_queued_once_a_batch_is_taken() {
        let (shared, mut source) = queue(Mode::Sync, 4);
        assert!(matches!(shared.offer(segment(0)), Offer::Queued));
        assert!(matches!(shared.offer(segment(0)), Offer::Full(_)));
        let held = std::thread::spawn({
            let shared = shared.clone();
            move || matches!(shared.offer_blocking(segment(0)), Offer::Queued)
        });
        std::thread::sleep(std::time::Duration::from_millis(150));
        assert!(
            !held.is_finished(),
            "the offer waits while the queue is full"
        );
        assert_eq!(source.next_batch(0, 4).unwrap().len(), 1);
        assert!(held.join().unwrap(), "queued once the batch was taken");
        assert_eq!(shared.queued(), 1);
    }
}
