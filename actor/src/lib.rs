//! The actor: registers with the learner, follows its weights, steps N environments with the
//! behaviour policy and hands the learner segments of T steps, each tagged with the weights
//! version that produced it. The loop is written once, in `session`, over a `Transport` with
//! two implementations: gRPC streams (`grpc`) and iceoryx2 shared memory (`shm`). Connection
//! losses (a learner restart) are retried with back-off; `pace` decides when the next segment
//! is collected.

mod grpc;
mod pace;
mod session;
mod shm;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use clap::Parser;
use ptn_proto::learner_client::LearnerClient;
use ptn_transport::BearerToken;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::session::Ended;

#[derive(Parser, Clone, Debug)]
pub struct Args {
    /// The learner's address: http://host:port, or https://host:port with --tls-ca.
    #[arg(long, default_value = "http://127.0.0.1:50051", value_parser = ptn_transport::parse_url)]
    pub learner: String,
    /// Environments this actor steps together.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=ptn_segment::MAX_COLLECTOR_ENVS as i64))]
    pub num_envs: u32,
    /// A name for the logs (default: host name and process id).
    #[arg(long)]
    pub actor_id: Option<String>,
    /// File holding the shared secret (else PTN_TOKEN, else none).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Largest message accepted from the learner or sent to it (a segment), in MiB.
    #[arg(long, default_value_t = 64, value_parser = ptn_transport::parse_message_mib)]
    pub max_message_mib: usize,
    /// Data plane: grpc (any host) or shm (iceoryx2 shared memory, on the learner's host).
    #[arg(long, default_value = "grpc", value_parser = ["grpc", "shm"])]
    pub transport: String,
    #[command(flatten)]
    pub tls: ptn_transport::tls::ClientTls,
}

type Client = LearnerClient<InterceptedService<Channel, BearerToken>>;

/// Runs until the learner's run is finished or the process is stopped: connects, works, and
/// reconnects with back-off.
pub async fn run(args: Args) -> Result<()> {
    let token = ptn_transport::load_token(args.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let auth = BearerToken::new(token).map_err(|e| anyhow!(e))?;
    // What no retry can fix (an https:// address without a CA, a token bound for a plain
    // link off this machine) ends the actor at once.
    args.tls
        .endpoint(&args.learner, auth.is_set())
        .map_err(|e| anyhow!(e))?;
    let actor_id = args.actor_id.clone().unwrap_or_else(default_actor_id);
    // The learner refuses such an id at every registration; no retry would get past that.
    ptn_transport::check_actor_id(&actor_id).map_err(|e| anyhow!("--actor-id: {e}"))?;
    let mut backoff = Backoff::default();
    let mut had_a_session = false;
    loop {
        let started = Instant::now();
        match session::session(&args, &actor_id, auth.clone()).await {
            Ok(Ended::Finished) => {
                tracing::info!(%actor_id, "the learner's run is finished; stopping");
                return Ok(());
            }
            Ok(Ended::Lost) => {
                had_a_session = true;
                backoff.lost(started.elapsed());
            }
            Err(err) => {
                let no_learner = (!had_a_session)
                    .then(|| session::no_learner_there(&err))
                    .flatten();
                if let Some(reason) = session::beyond_retry(&err).or(no_learner) {
                    return Err(anyhow!(reason));
                }
                tracing::warn!(%actor_id, "no session with the learner ({err:#}); retrying in {:?}", backoff.wait);
            }
        }
        tokio::time::sleep(backoff.wait).await;
        backoff.grow();
    }
}

/// The wait before the next connection: doubling from 200 ms up to 5 s while connecting
/// fails. A session that worked a while starts it afresh; one lost at once (a full
/// shared-memory plane, uploads refused) keeps it growing, so that an actor stuck so does not
/// register five times a second, each registration live for a whole lease.
#[derive(Debug)]
struct Backoff {
    wait: Duration,
}

impl Default for Backoff {
    fn default() -> Backoff {
        Backoff { wait: Self::FIRST }
    }
}

impl Backoff {
    const FIRST: Duration = Duration::from_millis(200);
    const MOST: Duration = Duration::from_secs(5);

    /// A session that lasted `lasted` was lost.
    fn lost(&mut self, lasted: Duration) {
        if lasted >= HEALTHY_SESSION {
            self.wait = Self::FIRST;
        }
    }

    /// After each wait.
    fn grow(&mut self) {
        self.wait = (self.wait * 2).min(Self::MOST);
    }
}

/// How long a session must last for its loss to count as an outage rather than a failure.
const HEALTHY_SESSION: Duration = Duration::from_secs(10);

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

#[cfg(test)]
mod tests {
    use super::*;

    /// The waits of a run of `events`: `Some(lasted)` a lost session, `None` a failed
    /// connection; each is followed by a wait.
    fn waits(events: &[Option<u64>]) -> Vec<u64> {
        let mut backoff = Backoff::default();
        events
            .iter()
            .map(|event| {
                if let Some(lasted) = event {
                    backoff.lost(Duration::from_secs(*lasted));
                }
                let wait = backoff.wait.as_millis() as u64;
                backoff.grow();
                wait
            })
            .collect()
    }

    #[test]
    fn failed_connections_double_the_wait_up_to_5_s() {
        assert_eq!(
            waits(&[None; 8]),
            [200, 400, 800, 1600, 3200, 5000, 5000, 5000]
        );
    }

    #[test]
    fn only_a_session_that_lasted_10_s_starts_the_wait_afresh() {
        // Lost within a second, three times: the actor backs off as if it had not connected.
        assert_eq!(
            waits(&[None, None, Some(1), Some(1), Some(9)]),
            [200, 400, 800, 1600, 3200]
        );
        // An outage after 10 s of work: the first retry comes soon.
        assert_eq!(
            waits(&[None, None, None, Some(10), None]),
            [200, 400, 800, 200, 400]
        );
    }
}
