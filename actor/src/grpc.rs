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
pub(crate) async fn serve(
    mut client: Client,
    learner: &Learner,
    actor_id: &str,
    max_message_bytes: usize,
) -> Result<Ended> {
    // Checked before the first segment is collected, from what every segment holds at least.
    let least =
        ptn_transport::least_segment_bytes(learner.cfg.env, learner.steps, learner.cfg.num_envs);
    check_size(least as usize, max_message_bytes)?;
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
        max_message_bytes,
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
        Err(status) => Err(upload_failure(status)),
    }
}

/// A segment of `bytes` fits this actor's message limit, or the actor stops: every later
/// segment is as large.
fn check_size(bytes: usize, limit: usize) -> Result<()> {
    if bytes <= limit {
        return Ok(());
    }
    let mib = |b: usize| b as f64 / f64::from(1 << 20);
    Err(session::Unretryable(format!(
        "a segment of at least {:.1} MiB is past this actor's message limit of {:.0} MiB \
         (--max-message-mib); an actor of fewer environments (--num-envs) sends smaller ones",
        mib(bytes),
        mib(limit)
    ))
    .into())
}

/// The upload's failure. A segment past a message limit (this actor's, which refuses to send
/// it, or the learner's) will be as large after any reconnection: the actor stops, saying
/// what makes segments smaller, as raising this actor's limit alone would only move the
/// refusal to the learner.
fn upload_failure(status: tonic::Status) -> anyhow::Error {
    if status.code() != tonic::Code::OutOfRange {
        return status.into();
    }
    session::Unretryable(format!(
        "a segment is past a gRPC message limit: {}; an actor of fewer environments \
         (--num-envs) sends smaller ones",
        status.message()
    ))
    .into()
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
    /// The largest message this actor sends (`--max-message-mib`).
    max_message_bytes: usize,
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
        // tonic's client would reset the stream over it, which reads as a lost connection.
        check_size(
            prost::Message::encoded_len(&message),
            self.max_message_bytes,
        )?;
        Ok(self.segments.blocking_send(message).is_ok())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_segment_past_a_message_limit_stops_the_actor_and_other_failures_reconnect() {
        let oversized = upload_failure(tonic::Status::out_of_range(
            "Error, encoded message length too large: found 70000000 bytes, the limit is: \
             67108864 bytes",
        ));
        let stop = session::beyond_retry(&oversized).expect("no reconnection makes it fit");
        assert!(
            stop.contains("found 70000000 bytes") && stop.contains("fewer environments"),
            "{stop}"
        );
        let too_wide = check_size(70 << 20, 64 << 20).unwrap_err();
        let stop = session::beyond_retry(&too_wide).expect("no reconnection makes it fit");
        assert!(
            stop.contains(
                "a segment of at least 70.0 MiB is past this actor's message limit of 64 MiB"
            ),
            "{stop}"
        );
        assert!(check_size(64 << 20, 64 << 20).is_ok());
        let lost = upload_failure(tonic::Status::unavailable("connection reset"));
        assert_eq!(
            session::beyond_retry(&lost),
            None,
            "a lost learner may come back"
        );
    }
}
