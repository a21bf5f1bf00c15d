//! The shared-memory plane: the loop writes each segment straight into a loaned iceoryx2 sample
//! and polls for weights with short sleeps (never a bare spin), while the runtime asks the
//! learner's `Status` whether it is still there: shared memory alone cannot tell a live learner
//! from a dead one. A send waiting on a full queue is given up when the heartbeat ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use ptn_model::checkpoint::{self, Contents};
use ptn_segment::Segment;
use ptn_tasks::TaskId;
use ptn_transport::Tag;
use ptn_transport::shm::ActorPorts;

use crate::Client;
use crate::session::{self, Ended, Learner, Refused, Transport, Woke};

/// Runs the loop over shared memory until it fails or the heartbeat ends the session.
pub(crate) async fn serve(client: Client, learner: &Learner) -> Result<Ended> {
    if learner.shm_key.is_empty() {
        return Err(Refused(tonic::Status::failed_precondition(
            "the learner serves no shared-memory data plane; use --transport grpc",
        ))
        .into());
    }
    let stop = Arc::new(AtomicBool::new(false));
    let mut work = session::spawn(learner, {
        let (key, task, stop) = (learner.shm_key.clone(), learner.cfg.env, stop.clone());
        move || Shm::open(&key, task, stop)
    });
    tokio::select! {
        done = &mut work => done?.map(|()| Ended::Lost),
        ended = session::heartbeat(client, learner) => {
            stop.store(true, Ordering::Relaxed);
            let worked = work.await?;
            // A finished run ends the actor whatever its last send met (a learner that
            // stopped taking segments): reconnecting would only find the learner gone.
            if ended == Ended::Finished {
                return Ok(Ended::Finished);
            }
            worked.map(|()| ended)
        }
    }
}

/// The loop's end of the plane.
struct Shm {
    ports: ActorPorts,
    task: TaskId,
    /// Set once the learner stops answering.
    stop: Arc<AtomicBool>,
}

impl Shm {
    fn open(key: &str, task: TaskId, stop: Arc<AtomicBool>) -> Result<Shm> {
        let ports = ActorPorts::open(key, stop.clone()).map_err(|e| anyhow!(e))?;
        Ok(Shm { ports, task, stop })
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

impl Transport for Shm {
    fn newer(&mut self, current: Option<u64>) -> Result<Option<(u64, Contents)>> {
        let Some(bytes) = self.ports.latest_weights().map_err(|e| anyhow!(e))? else {
            return Ok(None);
        };
        let contents = checkpoint::from_bytes(&bytes, "published weights")?;
        let version = weights_version(&contents)?;
        Ok((current != Some(version)).then_some((version, contents)))
    }

    fn wait(&mut self, deadline: Option<Instant>) -> Result<Woke> {
        if deadline.is_some_and(|deadline| Instant::now() >= deadline) {
            return Ok(Woke::Deadline);
        }
        if self.stopped() {
            return Ok(Woke::Lost);
        }
        std::thread::sleep(Duration::from_millis(1));
        Ok(Woke::Weights)
    }

    fn send(&mut self, segment: Segment, tag: Tag) -> Result<bool> {
        match self.ports.send_segment(&segment, self.task, tag) {
            Ok(()) => Ok(!self.stopped()),
            // Given up on a full queue once the learner stopped answering.
            Err(e) if self.stopped() => {
                tracing::debug!("segment given up as the session ends: {e}");
                Ok(false)
            }
            Err(e) => Err(anyhow!(e)),
        }
    }
}

/// The version a weights blob carries in its metadata (shared memory carries no other).
fn weights_version(contents: &Contents) -> Result<u64> {
    contents
        .meta("weights_version")?
        .parse()
        .context("weights_version is not a number")
}
