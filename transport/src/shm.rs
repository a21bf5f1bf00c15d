//! The same-host data plane over iceoryx2 shared memory: actors publish encoded segments into
//! a service the learner subscribes to, and the learner publishes each weights version into a
//! service that keeps the last one for late subscribers. Registration and status stay on
//! gRPC. Segments travel in the fixed layout of [`crate::layout`] (written in place by the
//! actor, checked in place by the learner); weights are the same safetensors bytes as on gRPC.
//!
//! Nodes of processes that died (an actor killed with SIGKILL) are cleaned up by iceoryx2
//! when the next node is created.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use ptn_rl::segment::Segment;
use ptn_tasks::TaskId;

use crate::layout;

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
const MAX_ACTORS: usize = 64;

type Factory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>;

/// Actors → learner: back-pressure instead of overwriting unread segments.
fn segments_service(node: &Node<Svc>, key: &str) -> Result<Factory, String> {
    let name = names(key).0;
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .max_publishers(MAX_ACTORS)
        .max_subscribers(4)
        .subscriber_max_buffer_size(8)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| format!("iceoryx2 service {name}: {e:?}"))
}

/// Learner → actors: only the newest version matters, and it is kept for late joiners.
fn weights_service(node: &Node<Svc>, key: &str) -> Result<Factory, String> {
    let name = names(key).1;
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(MAX_ACTORS)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| format!("iceoryx2 service {name}: {e:?}"))
}

/// The learner's end: receives segments, publishes weights.
pub struct LearnerPorts {
    _node: Node<Svc>,
    segments: Subscriber<Svc, [u8], ()>,
    weights: Publisher<Svc, [u8], ()>,
}

impl LearnerPorts {
    pub fn create(key: &str) -> Result<LearnerPorts, String> {
        let node = node()?;
        let segments = segments_service(&node, key)?
            .subscriber_builder()
            .create()
            .map_err(|e| format!("iceoryx2 subscriber: {e:?}"))?;
        let weights = weights_service(&node, key)?
            .publisher_builder()
            .initial_max_slice_len(1 << 20)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("iceoryx2 publisher: {e:?}"))?;
        Ok(LearnerPorts {
            _node: node,
            segments,
            weights,
        })
    }

    /// Hands the next segment's bytes, in shared memory, to `read` (if one is waiting); the
    /// sample is released when `read` returns.
    pub fn receive_with<T>(&self, read: impl FnOnce(&[u8]) -> T) -> Result<Option<T>, String> {
        match self.segments.receive() {
            Ok(Some(sample)) => Ok(Some(read(sample.payload()))),
            Ok(None) => Ok(None),
            Err(e) => Err(format!("iceoryx2 receive: {e:?}")),
        }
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
    pub fn open(key: &str) -> Result<ActorPorts, String> {
        let node = node()?;
        let segments = segments_service(&node, key)?
            .publisher_builder()
            .initial_max_slice_len(1 << 18)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| format!("iceoryx2 publisher: {e:?}"))?;
        let weights = weights_service(&node, key)?
            .subscriber_builder()
            .create()
            .map_err(|e| format!("iceoryx2 subscriber: {e:?}"))?;
        Ok(ActorPorts {
            _node: node,
            segments,
            weights,
        })
    }

    /// Publishes a segment written straight into shared memory in the fixed layout.
    pub fn send_segment(&self, segment: &Segment, task: TaskId) -> Result<(), String> {
        let mut sample = self
            .segments
            .loan_slice_uninit(layout::encoded_len(segment))
            .map_err(|e| format!("iceoryx2 loan: {e:?}"))?;
        layout::encode_into(segment, task, sample.payload_mut());
        // SAFETY: encode_into wrote every byte of the payload.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| format!("iceoryx2 send: {e:?}"))?;
        Ok(())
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
