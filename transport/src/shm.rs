//! The same-host data plane over iceoryx2 shared memory: actors publish encoded segments into
//! a service the learner subscribes to, and the learner publishes each weights version into a
//! service that keeps the last one for late subscribers. Registration and status stay on
//! gRPC. Segments travel in the fixed layout of [`crate::layout`] (written in place by the
//! actor, checked in place by the learner, whose segments then read the sample until its
//! batch copies them out); weights are the same safetensors bytes as on gRPC.
//!
//! Nodes of processes that died (an actor killed with SIGKILL) are cleaned up by iceoryx2
//! when the next node is created.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};

use ptn_segment::{Backing, Segment};
use ptn_tasks::TaskId;

use crate::{Expect, Tag, layout};

/// A segment taken off the plane: its tag and the checked segment, or why it was refused.
pub type Received = Result<(Tag, Segment), String>;

type Svc = ipc_threadsafe::Service;

/// Service names of one learner.
fn names(key: &str) -> (String, String) {
    (format!("ptn/{key}/segments"), format!("ptn/{key}/weights"))
}

fn node() -> Result<Node<Svc>, String> {
    // iceoryx2 warns that it runs on its default configuration, which is what we want.
    set_log_level(LogLevel::Error);
    NodeBuilder::new()
        .create::<Svc>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))
}

fn service_name(name: &str) -> Result<ServiceName, String> {
    name.try_into()
        .map_err(|e| format!("iceoryx2 service name {name}: {e:?}"))
}

/// Segment and weights services are created with these bounds by whichever side comes first.
pub const MAX_ACTORS: usize = 64;

/// Why an actor beyond [`MAX_ACTORS`] cannot join: iceoryx2's own error names a bound, not
/// what to do about it.
fn plane_full() -> String {
    format!(
        "the shared-memory plane is full: a learner takes at most {MAX_ACTORS} shared-memory \
         actors on its host (more can join it with --transport grpc)"
    )
}

/// How long a segment is sent again while no learner's subscriber is connected to take it.
const DELIVERY_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// Processes that may hold either service open at once: every actor and the learner
/// (iceoryx2's default, 20, would refuse the 20th actor).
const MAX_NODES: usize = MAX_ACTORS + 1;

/// Segment samples the learner may hold at once (queued segments, the batch being learned
/// from, and released samples not yet handed back); iceoryx2 sizes every actor's pool of
/// samples to cover them.
const HELD_SEGMENTS: usize = 28;

/// Released samples go back to their actor only after this many later ones have been
/// released. Handed back at once, a sample is the next one its actor loans (iceoryx2 reuses
/// the most recently returned), so the actor's write of the next segment lands on lines
/// that the learner's core has just read and still caches, and every line has to be taken
/// back from it. Measured on an AMD EPYC (two cores, 1 MiB of L2 each) with Hopper's 138 kB
/// segments: 57 000 segments/s handed back at once, 142 000 after 8 later ones, 200 000
/// after 12.
const COOLING_SEGMENTS: usize = 12;

/// Segments waiting in the learner's receive queue at most; an actor's send waits beyond.
const QUEUED_SEGMENTS: usize = 8;

/// Samples an actor streaming to an idle learner keeps in rotation: queued, then cooling.
pub const SEGMENTS_IN_ROTATION: usize = QUEUED_SEGMENTS + COOLING_SEGMENTS;

type Factory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>;

/// Actors → learner: back-pressure instead of overwriting unread segments. The learner is
/// the one reader: a second subscriber is refused, so no other process on the host can
/// subscribe, never read, and so hold every actor's sends back.
fn segments_service(node: &Node<Svc>, key: &str) -> Result<Factory, String> {
    let name = names(key).0;
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .max_nodes(MAX_NODES)
        .max_publishers(MAX_ACTORS)
        .max_subscribers(1)
        .subscriber_max_buffer_size(QUEUED_SEGMENTS)
        .subscriber_max_borrowed_samples(HELD_SEGMENTS)
        .payload_alignment(Alignment::new(8).expect("a power of two"))
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| service_error(&name, e))
}

/// A service that would not open: the node bound is the one a 65th actor meets first.
fn service_error(name: &str, e: PublishSubscribeOpenOrCreateError) -> String {
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::ExceedsMaxNumberOfNodes,
        ) => plane_full(),
        e => format!("iceoryx2 service {name}: {e:?}"),
    }
}

/// Learner → actors: only the newest version matters, and it is kept for late joiners.
fn weights_service(node: &Node<Svc>, key: &str) -> Result<Factory, String> {
    let name = names(key).1;
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .max_nodes(MAX_NODES)
        .max_publishers(1)
        .max_subscribers(MAX_ACTORS)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| service_error(&name, e))
}

/// The learner's end: receives segments, publishes weights.
pub struct LearnerPorts {
    _node: Node<Svc>,
    /// Every sample held by segments holds a clone, so the count beyond this one is theirs.
    inbox: Arc<Inbox>,
    weights: Publisher<Svc, [u8], ()>,
}

type SegmentSample = Sample<Svc, [u8], ()>;

/// The segment subscriber and the samples released but not yet handed back. Fields drop in
/// order: the cooling samples go back while the subscriber still lives.
struct Inbox {
    /// At most `COOLING_SEGMENTS`, oldest first.
    cooling: std::sync::Mutex<std::collections::VecDeque<SegmentSample>>,
    /// A subscriber that is gone lets its publishers take back what it borrowed, so each
    /// held sample keeps it alive (and is counted by it).
    subscriber: Subscriber<Svc, [u8], ()>,
}

impl Inbox {
    fn cooling(&self) -> std::sync::MutexGuard<'_, std::collections::VecDeque<SegmentSample>> {
        // A panic elsewhere while holding the lock leaves a valid queue.
        self.cooling
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Samples borrowed from the actors: held by segments, or cooling.
    fn borrowed(self: &Arc<Self>) -> usize {
        Arc::strong_count(self) - 1 + self.cooling().len()
    }

    /// Queues a released sample, handing back the oldest beyond `COOLING_SEGMENTS`.
    fn release(&self, sample: SegmentSample) {
        let oldest = {
            let mut cooling = self.cooling();
            cooling.push_back(sample);
            (cooling.len() > COOLING_SEGMENTS).then(|| cooling.pop_front())
        };
        drop(oldest);
    }
}

/// A received segment sample that segments read in place; dropping the last of them
/// releases it to the inbox's cooling queue.
struct HeldSample {
    /// The payload's address and length, read once on receipt (iceoryx2 keeps them in a
    /// chunk header that the actor can write).
    payload: *const u8,
    len: usize,
    /// Held, not read: `payload` points into it. Taken only on drop.
    sample: Option<SegmentSample>,
    inbox: Arc<Inbox>,
}

impl Drop for HeldSample {
    fn drop(&mut self) {
        if let Some(sample) = self.sample.take() {
            self.inbox.release(sample);
        }
    }
}

const _: () = {
    const fn send<T: Send>() {}
    const fn send_sync<T: Send + Sync>() {}
    send::<SegmentSample>();
    send_sync::<Subscriber<Svc, [u8], ()>>();
};

// SAFETY: besides the pointer (to the sample's read-only mapping, valid until the sample is
// handed back), every field is Send (checked above; the inbox's samples sit behind a
// mutex), and shared references only read the payload; the sample is released once, on
// drop, and handed back later, which iceoryx2 allows on any thread.
unsafe impl Send for HeldSample {}
unsafe impl Sync for HeldSample {}

// SAFETY: the payload stays mapped at this address until the sample is released, and its
// actor does not write it through iceoryx2 before then.
unsafe impl Backing for HeldSample {
    fn bytes(&self) -> &[u8] {
        // SAFETY: the address and length iceoryx2 gave on receipt, of a live sample.
        unsafe { std::slice::from_raw_parts(self.payload, self.len) }
    }
}

impl LearnerPorts {
    pub fn create(key: &str) -> Result<LearnerPorts, String> {
        let node = node()?;
        let segments = segments_service(&node, key)?
            .subscriber_builder()
            .create()
            .map_err(|e| match e {
                SubscriberCreateError::ExceedsMaxSupportedSubscribers => format!(
                    "another process already reads the shared-memory segments of learner {key}"
                ),
                e => format!("iceoryx2 subscriber: {e:?}"),
            })?;
        let weights = weights_service(&node, key)?
            .publisher_builder()
            .initial_max_slice_len(1 << 20)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("iceoryx2 publisher: {e:?}"))?;
        Ok(LearnerPorts {
            _node: node,
            inbox: Arc::new(Inbox {
                cooling: Default::default(),
                subscriber: segments,
            }),
            weights,
        })
    }

    /// The next segment waiting, if any, checked against `expect`: read in place while fewer
    /// than `HELD_SEGMENTS - 1` samples are borrowed (the sample cools once the segment
    /// drops), copied out and handed back at once otherwise, so receiving never stalls on
    /// the trainer.
    pub fn receive_segment(&self, expect: &Expect) -> Result<Option<Received>, String> {
        let sample = match self.inbox.subscriber.receive() {
            Ok(Some(sample)) => sample,
            Ok(None) => return Ok(None),
            Err(e) => return Err(format!("iceoryx2 receive: {e:?}")),
        };
        // Only this receive adds borrows, and one stays free for the next receive.
        if self.inbox.borrowed() + 1 >= HELD_SEGMENTS {
            return Ok(Some(layout::decode(sample.payload(), expect)));
        }
        let payload = sample.payload();
        let held = Arc::new(HeldSample {
            payload: payload.as_ptr(),
            len: payload.len(),
            sample: Some(sample),
            inbox: self.inbox.clone(),
        });
        Ok(Some(layout::decode_in_place(held, expect)))
    }

    /// Hands the last weights to subscribers that joined since (iceoryx2 delivers a service's
    /// history when the publisher next looks at its connections).
    pub fn update_connections(&self) -> Result<(), String> {
        self.weights
            .update_connections()
            .map_err(|e| format!("iceoryx2 connections: {e:?}"))
    }

    pub fn publish_weights(&self, bytes: &[u8]) -> Result<(), String> {
        let sample = self
            .weights
            .loan_slice_uninit(bytes.len())
            .map_err(|e| format!("iceoryx2 loan: {e:?}"))?;
        sample
            .write_from_slice(bytes)
            .send()
            .map_err(|e| format!("iceoryx2 send: {e:?}"))?;
        Ok(())
    }
}

/// An actor's end: publishes segments, receives weights.
pub struct ActorPorts {
    _node: Node<Svc>,
    segments: Publisher<Svc, [u8], ()>,
    weights: Subscriber<Svc, [u8], ()>,
}

impl ActorPorts {
    /// Opens the plane of the learner at `key`. A send waits while the learner's queue is
    /// full, until `abandon` is set: a learner killed with its queue full leaves a subscriber
    /// that counts as connected until another node starts on the host, and only the actor's
    /// heartbeat can tell that it is gone.
    pub fn open(key: &str, abandon: Arc<AtomicBool>) -> Result<ActorPorts, String> {
        let node = node()?;
        let segments = segments_service(&node, key)?
            .publisher_builder()
            .initial_max_slice_len(1 << 18)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .set_backpressure_handler(move |_: &BackpressureInfo| {
                if abandon.load(Ordering::Relaxed) {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| match e {
                PublisherCreateError::ExceedsMaxSupportedPublishers => plane_full(),
                e => format!("iceoryx2 publisher: {e:?}"),
            })?;
        let weights = weights_service(&node, key)?
            .subscriber_builder()
            .create()
            .map_err(|e| match e {
                SubscriberCreateError::ExceedsMaxSupportedSubscribers => plane_full(),
                e => format!("iceoryx2 subscriber: {e:?}"),
            })?;
        Ok(ActorPorts {
            _node: node,
            segments,
            weights,
        })
    }

    /// Publishes a segment written straight into shared memory in the fixed layout, sent
    /// again until the learner's subscriber takes it: a publisher the learner has not yet
    /// connected to (just opened, among many joining at once) reaches no one, and its
    /// segment would be lost. Fails when no learner takes it within `DELIVERY_WAIT`, or when
    /// the send is abandoned while it waits on a full queue.
    pub fn send_segment(&self, segment: &Segment, task: TaskId, tag: Tag) -> Result<(), String> {
        let until = std::time::Instant::now() + DELIVERY_WAIT;
        loop {
            let mut sample = self
                .segments
                .loan_slice_uninit(layout::encoded_len(segment))
                .map_err(|e| format!("iceoryx2 loan: {e:?}"))?;
            layout::encode_into(segment, task, tag, sample.payload_mut());
            // SAFETY: encode_into wrote every byte of the payload.
            let sample = unsafe { sample.assume_init() };
            let delivered = sample.send().map_err(|e| format!("iceoryx2 send: {e:?}"))?;
            if delivered > 0 {
                return Ok(());
            }
            if std::time::Instant::now() >= until {
                return Err(format!(
                    "no learner took the segment within {DELIVERY_WAIT:?} (is it still running?)"
                ));
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }

    /// The newest weights waiting, if any (older ones are skipped).
    pub fn latest_weights(&self) -> Result<Option<Vec<u8>>, String> {
        let mut latest = None;
        loop {
            match self.weights.receive() {
                Ok(Some(sample)) => latest = Some(sample.payload().to_vec()),
                Ok(None) => return Ok(latest),
                Err(e) => return Err(format!("iceoryx2 receive: {e:?}")),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use ptn_segment::normalize::RunningMeanStd;

    use super::*;

    fn segment(tag: f32) -> Segment {
        let (steps, obs_dim, act_dim) = (4, 11, 3);
        let floats = |len: usize| vec![tag; len].into();
        Segment {
            weights_version: 0,
            num_envs: 1,
            steps,
            obs_dim,
            act_dim,
            obs: floats(steps * obs_dim),
            actions: floats(steps * act_dim),
            log_probs: floats(steps),
            rewards: floats(steps),
            terminated: vec![false; steps],
            truncated: vec![false; steps],
            truncated_obs: vec![],
            last_obs: floats(obs_dim),
            obs_stats: RunningMeanStd::new(obs_dim),
            return_stats: RunningMeanStd::new(1),
            episodes: vec![],
        }
    }

    fn expect() -> Expect {
        Expect {
            task: TaskId::Hopper,
            obs_dim: 11,
            act_dim: 3,
            steps: 4,
            max_envs: 1,
            newest_version: 0,
        }
    }

    /// Sends one segment and receives it.
    fn pass(actor: &ActorPorts, learner: &LearnerPorts, value: f32) -> Segment {
        let tag = Tag {
            registration: 7,
            sequence: value as u64,
        };
        actor
            .send_segment(&segment(value), TaskId::Hopper, tag)
            .unwrap();
        let (received, segment) = learner
            .receive_segment(&expect())
            .unwrap()
            .expect("one waiting")
            .unwrap();
        assert_eq!(received, tag, "the tag crosses with the segment");
        segment
    }

    #[test]
    fn held_segments_read_shared_memory_until_the_limit_then_are_copied() {
        let key = format!("test-held-{}", std::process::id());
        let learner = LearnerPorts::create(&key).unwrap();
        let actor = ActorPorts::open(&key, Arc::default()).unwrap();
        let held: Vec<_> = (0..HELD_SEGMENTS + 4)
            .map(|i| pass(&actor, &learner, i as f32))
            .collect();
        for (i, s) in held.iter().enumerate() {
            assert!(
                s.obs.iter().all(|v| *v == i as f32),
                "segment {i} kept its values"
            );
            assert_eq!(s.obs.is_view(), i < HELD_SEGMENTS - 1, "segment {i}");
        }
        drop(held);
        // The cooling samples still count against the limit.
        let held: Vec<_> = (0..HELD_SEGMENTS)
            .map(|i| pass(&actor, &learner, i as f32))
            .collect();
        let views = held.iter().filter(|s| s.obs.is_view()).count();
        assert_eq!(views, HELD_SEGMENTS - 1 - COOLING_SEGMENTS);
        assert!(held.iter().take(views).all(|s| s.obs.is_view()));
        assert_eq!(
            held[HELD_SEGMENTS - 1].rewards[3],
            (HELD_SEGMENTS - 1) as f32
        );
    }

    #[test]
    fn a_released_sample_is_reused_only_after_the_cooling_ones() {
        let key = format!("test-cooling-{}", std::process::id());
        let learner = LearnerPorts::create(&key).unwrap();
        let actor = ActorPorts::open(&key, Arc::default()).unwrap();
        let mut last_seen = std::collections::HashMap::new();
        for i in 0..5 * HELD_SEGMENTS {
            let s = pass(&actor, &learner, i as f32);
            assert!(s.obs.is_view(), "segment {i} was read in place");
            assert_eq!(s.rewards[0], i as f32);
            if let Some(before) = last_seen.insert(s.obs.as_ptr() as usize, i) {
                assert!(
                    i - before > COOLING_SEGMENTS,
                    "segment {i} reused the sample of segment {before}"
                );
            }
        }
        assert!(
            last_seen.len() <= COOLING_SEGMENTS + 3,
            "{} distinct samples: released ones are reused once cooled",
            last_seen.len()
        );
    }

    #[test]
    fn as_many_actors_as_the_plane_takes_send_and_one_more_is_refused() {
        let key = format!("test-many-{}", std::process::id());
        let learner = LearnerPorts::create(&key).unwrap();
        let actors: Vec<_> = (0..MAX_ACTORS)
            .map(|i| {
                ActorPorts::open(&key, Arc::default()).unwrap_or_else(|e| panic!("actor {i}: {e}"))
            })
            .collect();
        for (i, actor) in actors.iter().enumerate() {
            pass(actor, &learner, i as f32);
        }
        let refused = ActorPorts::open(&key, Arc::default())
            .err()
            .expect("one actor too many");
        assert!(
            refused.contains("the shared-memory plane is full")
                && refused.contains("--transport grpc"),
            "{refused}"
        );
    }

    #[test]
    fn a_send_waiting_on_a_full_queue_ends_once_abandoned() {
        let key = format!("test-abandon-{}", std::process::id());
        let learner = LearnerPorts::create(&key).unwrap();
        let abandon = Arc::new(AtomicBool::new(false));
        let actor = ActorPorts::open(&key, abandon.clone()).unwrap();
        // A learner that has received counts as connected, as a killed one still does.
        pass(&actor, &learner, 0.0);
        for i in 0..QUEUED_SEGMENTS {
            actor
                .send_segment(&segment(i as f32), TaskId::Hopper, Tag::default())
                .unwrap_or_else(|e| panic!("segment {i} fits the queue: {e}"));
        }
        let started = std::time::Instant::now();
        let setter = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(300));
            abandon.store(true, Ordering::Relaxed);
        });
        let err = actor
            .send_segment(&segment(-1.0), TaskId::Hopper, Tag::default())
            .unwrap_err();
        setter.join().unwrap();
        assert!(
            started.elapsed() >= std::time::Duration::from_millis(300),
            "the send waited on the full queue until abandoned"
        );
        assert!(err.contains("UnableToDeliver"), "{err}");
    }

    #[test]
    fn a_second_reader_of_the_segments_is_refused_and_the_actors_send_on() {
        let key = format!("test-reader-{}", std::process::id());
        let learner = LearnerPorts::create(&key).unwrap();
        let actor = ActorPorts::open(&key, Arc::default()).unwrap();
        let err = LearnerPorts::create(&key)
            .err()
            .expect("one reader of the segments");
        assert!(
            err.contains("already reads the shared-memory segments"),
            "{err}"
        );
        // More segments than the queue holds: a second reader that never read would have
        // held these sends back.
        for i in 0..2 * QUEUED_SEGMENTS {
            pass(&actor, &learner, i as f32);
        }
    }

    /// The environment variable that hands [`holds_a_learner_end_until_killed`] its key.
    const CHILD_KEY: &str = "PTN_TEST_SHM_CHILD_KEY";

    /// Not a check: the learner process that
    /// [`a_killed_learners_reader_gives_way_to_the_next_learner`] starts and kills.
    #[test]
    #[ignore = "the child process of a_killed_learners_reader_gives_way_to_the_next_learner"]
    fn holds_a_learner_end_until_killed() {
        let key = std::env::var(CHILD_KEY).expect("run only as that test's child");
        let _learner = LearnerPorts::create(&key).unwrap();
        println!("holding {key}");
        std::thread::sleep(std::time::Duration::from_secs(120));
    }

    /// A learner in a container is process 1 after every restart, and so opens the plane of
    /// the same key as the one killed before it: the dead one's reader must not count.
    #[test]
    fn a_killed_learners_reader_gives_way_to_the_next_learner() {
        use std::io::BufRead;
        let key = format!("test-killed-{}", std::process::id());
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "shm::tests::holds_a_learner_end_until_killed"])
            .args(["--ignored", "--nocapture", "--test-threads", "1"])
            .env(CHILD_KEY, &key)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        let held = lines.find(|line| {
            line.as_ref()
                .is_ok_and(|l| l.contains("holding test-killed"))
        });
        assert!(held.is_some(), "the child learner opened the plane");
        child.kill().unwrap();
        child.wait().unwrap();
        let learner = LearnerPorts::create(&key).expect("the dead learner's reader gave way");
        let actor = ActorPorts::open(&key, Arc::default()).unwrap();
        pass(&actor, &learner, 1.0);
    }

    #[test]
    fn a_segment_no_learner_takes_is_an_error_not_a_silent_loss() {
        let key = format!("test-nobody-{}", std::process::id());
        let actor = ActorPorts::open(&key, Arc::default()).unwrap();
        let err = actor
            .send_segment(&segment(1.0), TaskId::Hopper, Tag::default())
            .unwrap_err();
        assert!(err.contains("no learner took the segment"), "{err}");
    }
}
