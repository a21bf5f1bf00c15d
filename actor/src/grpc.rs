//! The gRPC plane: weights arrive on a `WatchWeights` stream and segments leave on an
//! `UploadSegments` stream, both driven by tasks on the runtime; the loop's thread meets them
//! through a slot for the newest weights and a short channel of encoded segments. A lost
//! learner shows as the end of either stream, or as the heartbeat's verdict; the run's end
//! shows as that verdict or as an upload the learner ended saying so.

use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use anyhow::{Result, anyhow};
use ptn_model::checkpoint::{self, Contents};
use ptn_proto::{WatchWeightsRequest, Weights};
use ptn_segment::Segment;
use ptn_tasks::TaskId;
use ptn_transport::{Tag, encode_segment};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use crate::Client;
use crate::session::{self, Ended, Learner, PROTOCOL, Transport, Woke};

/// Runs the loop over gRPC until it fails, either stream ends or the heartbeat ends the
/// session.
pub(crate) async fn serve(mut client: Client, learner: &Learner, actor_id: &str) -> Result<Ended> {
    let latest = Arc::new(Latest::default());
    let mut weights = client
        .watch_weights(WatchWeightsRequest { protocol: PROTOCOL })
        .await?
        .into_inner();
    let watcher = tokio::spawn({
        let latest = latest.clone();
        async move {
            let failure = loop {
                match weights.message().await {
                    Ok(Some(w)) => latest.update(|slot| slot.unseen = Some(w)),
                    Ok(None) => break None,
                    Err(status) => break Some(status),
                }
            };
            latest.update(|slot| {
                slot.ended = true;
                slot.failure = failure;
            });
        }
    });
    let (segments, segments_rx) = mpsc::channel(2);
    let upload = tokio::spawn({
        let mut client = client.clone();
        async move {
            client
                .upload_segments(ReceiverStream::new(segments_rx))
                .await
        }
    });
    let grpc = Grpc {
        latest,
        segments,
        actor_id: actor_id.to_owned(),
        task: learner.cfg.env,
    };
    // The loop's end of the upload goes with it: its end closes the stream.
    let stop = grpc.latest.clone();
    let mut work = session::spawn(learner, move || Ok(grpc));
    let heartbeat = session::heartbeat(client, learner);
    let verdict = tokio::select! {
        result = &mut work => {
            result??;
            None
        }
        ended = heartbeat => Some(ended),
    };
    watcher.abort();
    if let Some(ended) = verdict {
        // Wake the loop, which then ends at its next wait for weights.
        stop.update(|slot| slot.ended = true);
        upload.abort();
        let _ = work.await;
        return Ok(ended);
    }
    match upload.await? {
        Ok(summary) if summary.get_ref().run_finished => Ok(Ended::Finished),
        Ok(_) => Ok(Ended::Lost),
        Err(status) => Err(status.into()),
    }
}

/// The newest weights from the stream, for the loop's thread. The loop waits on a condition
/// variable rather than on the runtime's timer, which would panic under a thread still
/// waiting when the runtime shuts down.
#[derive(Default)]
struct Latest {
    slot: Mutex<Slot>,
    changed: Condvar,
}

#[derive(Default)]
struct Slot {
    /// Weights the loop has not looked at (older ones are replaced).
    unseen: Option<Weights>,
    /// The stream has ended.
    ended: bool,
    /// Why, when it failed (weights larger than `--max-message-mib`, for one).
    failure: Option<tonic::Status>,
}

impl Latest {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn update(&self, change: impl FnOnce(&mut Slot)) {
        change(&mut self.lock());
        self.changed.notify_all();
    }
}

/// The loop's end of the plane.
struct Grpc {
    latest: Arc<Latest>,
    segments: mpsc::Sender<ptn_proto::Segment>,
    actor_id: String,
    task: TaskId,
}

impl Transport for Grpc {
    fn newer(&mut self, current: Option<u64>) -> Result<Option<(u64, Contents)>> {
        let Some(w) = self.latest.lock().unseen.take() else {
            return Ok(None);
        };
        if current == Some(w.version) {
            return Ok(None);
        }
        let contents = checkpoint::from_bytes(&w.safetensors, "published weights")?;
        Ok(Some((w.version, contents)))
    }

    fn wait(&mut self, deadline: Option<Instant>) -> Result<Woke> {
        let waiting = |slot: &mut Slot| slot.unseen.is_none() && !slot.ended;
        let slot = self.latest.lock();
        let slot = match deadline {
            None => self.latest.changed.wait_while(slot, waiting),
            Some(deadline) => {
                let left = deadline.saturating_duration_since(Instant::now());
                let woke = self.latest.changed.wait_timeout_while(slot, left, waiting);
                Ok(woke.unwrap_or_else(PoisonError::into_inner).0)
            }
        }
        .unwrap_or_else(PoisonError::into_inner);
        if slot.unseen.is_some() {
            Ok(Woke::Weights)
        } else if slot.ended {
            Err(match &slot.failure {
                Some(status) => status.clone().into(),
                None => anyhow!("weights stream ended"),
            })
        } else {
            Ok(Woke::Deadline)
        }
    }

    fn send(&mut self, segment: Segment, tag: Tag) -> Result<bool> {
        let message = encode_segment(&segment, &self.actor_id, self.task, tag);
        Ok(self.segments.blocking_send(message).is_ok())
    }
}
