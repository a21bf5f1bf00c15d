//! One connection's worth of work, the same on every transport: register, then, on a thread of
//! its own (collection stays off the async runtime), adopt the newest weights, let the pacer
//! say whether to wait for newer ones, collect a segment, hand it to the transport, repeat.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use ptn_model::Config;
use ptn_model::checkpoint::Contents;
use ptn_proto::learner_client::LearnerClient;
use ptn_proto::{HeartbeatRequest, Protocol, RegisterRequest};
use ptn_sample::Collector;
use ptn_segment::Segment;
use ptn_transport::{BearerToken, Tag};
use tokio::task::JoinHandle;

use crate::pace::Pacer;
use crate::{Args, Client, grpc, shm};

/// The wire protocol this actor speaks.
pub(crate) const PROTOCOL: i32 = Protocol::V1 as i32;

/// How segments leave the loop and weights reach it, on the loop's thread. A lost learner
/// shows as a failed wait or hand-over, or as [`Woke::Lost`] / `false` where the transport
/// learns of it beside the loop.
pub(crate) trait Transport {
    /// The newest weights waiting, with their version, unless that is `current`.
    fn newer(&mut self, current: Option<u64>) -> Result<Option<(u64, Contents)>>;
    /// Blocks until newer weights may be waiting, or until `deadline`.
    fn wait(&mut self, deadline: Option<Instant>) -> Result<Woke>;
    /// Hands a segment, tagged with its registration and sequence number, to the learner;
    /// `false` once the learner is gone.
    fn send(&mut self, segment: Segment, tag: Tag) -> Result<bool>;
}

/// Why a [`Transport::wait`] ended.
pub(crate) enum Woke {
    /// Weights may be waiting.
    Weights,
    /// The deadline passed.
    Deadline,
    /// The learner is gone: the session is over.
    Lost,
}

/// What registration tells the actor.
pub(crate) struct Learner {
    pub cfg: Config,
    pub steps: usize,
    pub sync_wait: Duration,
    /// The learner's shared-memory services (empty: it serves none).
    pub shm_key: String,
    /// This registration, which names the actor's segments and heartbeats.
    pub registration: u64,
    /// How often to renew the registration's lease.
    pub heartbeat: Duration,
}

/// How a session ended without an error.
#[derive(Debug, PartialEq)]
pub(crate) enum Ended {
    /// The learner went away (or forgot this registration): connect and register again.
    Lost,
    /// The learner's run is finished: the actor is done.
    Finished,
}

/// A registration the learner refused for a reason that retrying cannot change.
#[derive(Debug)]
pub(crate) struct Refused(pub tonic::Status);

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

/// Why the session ended, in words, where no reconnection can change it.
#[derive(Debug)]
pub(crate) struct Unretryable(pub String);

impl std::fmt::Display for Unretryable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Unretryable {}

/// One connection's worth of work.
pub(crate) async fn session(args: &Args, actor_id: &str, auth: BearerToken) -> Result<Ended> {
    let mut client = connect(args, auth).await?;
    let Some(learner) = register(&mut client, args, actor_id).await? else {
        return Ok(Ended::Finished);
    };
    tracing::info!(%actor_id, task = %learner.cfg.env, envs = args.num_envs, steps = learner.steps, transport = %args.transport, "registered");
    let served = if args.transport == "shm" {
        shm::serve(client, &learner).await
    } else {
        grpc::serve(client, &learner, actor_id, args.max_message_mib << 20).await
    };
    // Once registered, a failure is a lost learner like any other: the back-off starts
    // afresh, so a learner that finishes just after an outage still finds the actor in time
    // to tell it.
    served.or_else(|err| {
        if beyond_retry(&err).is_some() {
            return Err(err);
        }
        tracing::warn!(%actor_id, "the session with the learner ended ({err:#}); reconnecting");
        Ok(Ended::Lost)
    })
}

/// Why an actor that has never had a session must stop: the address serves another service
/// (an evaluator, say). Once a learner answered there, the same answer may come from a proxy
/// in front of a restarting learner, and is retried.
pub(crate) fn no_learner_there(err: &anyhow::Error) -> Option<String> {
    let status = err.downcast_ref::<tonic::Status>()?;
    (status.code() == tonic::Code::Unimplemented).then(|| match status.message() {
        "" => "the address does not serve a PTN learner (check --learner)".to_owned(),
        said => format!("the address does not serve a PTN learner (check --learner): {said}"),
    })
}

/// Why the actor must stop, for an error that no reconnection can change (a refused
/// registration, a refused token); `None` for a lost learner, which reconnecting may bring back.
pub(crate) fn beyond_retry(err: &anyhow::Error) -> Option<String> {
    if let Some(refused) = err.downcast_ref::<Refused>() {
        return Some(refused.to_string());
    }
    if let Some(unretryable) = err.downcast_ref::<Unretryable>() {
        return Some(unretryable.to_string());
    }
    let status = err.downcast_ref::<tonic::Status>()?;
    match status.code() {
        tonic::Code::Unauthenticated => Some(format!(
            "the learner refused this actor: {}",
            status.message()
        )),
        // tonic's answer to a message past this end's limit: the next one will be as large.
        tonic::Code::OutOfRange => Some(format!(
            "a message from the learner is larger than this actor takes (raise \
             --max-message-mib): {}",
            status.message()
        )),
        _ => None,
    }
}

/// Renews the lease every heartbeat interval. Resolves with [`Ended::Finished`] once the
/// learner says the run is finished, and with [`Ended::Lost`] when it has forgotten this
/// registration or has not answered three heartbeats in a row.
pub(crate) async fn heartbeat(mut client: Client, learner: &Learner) -> Ended {
    let request = HeartbeatRequest {
        protocol: PROTOCOL,
        registration_id: learner.registration,
    };
    let mut misses = 0;
    while misses < 3 {
        tokio::time::sleep(learner.heartbeat).await;
        let reply = tokio::time::timeout(learner.heartbeat.max(Duration::from_millis(500)), {
            client.heartbeat(request)
        })
        .await;
        misses = match reply {
            Ok(Ok(reply)) if reply.get_ref().run_finished => return Ended::Finished,
            Ok(Ok(_)) => 0,
            Ok(Err(status)) if status.code() == tonic::Code::FailedPrecondition => {
                tracing::warn!("the learner dropped this actor: {}", status.message());
                return Ended::Lost;
            }
            Ok(Err(_)) | Err(_) => misses + 1,
        };
    }
    tracing::warn!("the learner did not answer three heartbeats");
    Ended::Lost
}

async fn connect(args: &Args, auth: BearerToken) -> Result<Client> {
    let channel = args
        .tls
        .endpoint(&args.learner, auth.is_set())
        .map_err(anyhow::Error::msg)?
        .connect()
        .await?;
    let limit = args.max_message_mib << 20;
    Ok(LearnerClient::with_interceptor(channel, auth)
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit))
}

/// Registers; `None` when the learner's run is finished. A refusal that retrying cannot
/// change comes back as [`Refused`].
async fn register(client: &mut Client, args: &Args, actor_id: &str) -> Result<Option<Learner>> {
    let reply = client
        .register(RegisterRequest {
            protocol: PROTOCOL,
            actor_id: actor_id.to_owned(),
            num_envs: args.num_envs,
            shared_memory: args.transport == "shm",
        })
        .await
        .map_err(|status| match status.code() {
            tonic::Code::InvalidArgument
            | tonic::Code::FailedPrecondition
            | tonic::Code::PermissionDenied => anyhow::Error::new(Refused(status)),
            _ => status.into(),
        })?
        .into_inner();
    if reply.run_finished {
        return Ok(None);
    }
    if reply.registration_id == 0 {
        anyhow::bail!("the learner sent no registration id (an older learner?)");
    }
    Ok(Some(Learner {
        cfg: toml::from_str(&reply.config_toml).context("the learner's configuration")?,
        steps: reply.segment_steps as usize,
        sync_wait: Duration::from_millis(reply.sync_wait_ms as u64),
        shm_key: reply.shm_key,
        registration: reply.registration_id,
        heartbeat: Duration::from_millis(reply.heartbeat_ms.max(100) as u64),
    }))
}

/// Starts the loop on a blocking thread with the transport `open` makes there.
pub(crate) fn spawn<T: Transport>(
    learner: &Learner,
    open: impl FnOnce() -> Result<T> + Send + 'static,
) -> JoinHandle<Result<()>> {
    let (cfg, steps, sync_wait) = (learner.cfg.clone(), learner.steps, learner.sync_wait);
    let registration = learner.registration;
    tokio::task::spawn_blocking(move || {
        let transport = open()?;
        let seed = cfg.seed;
        let collector = Collector::new(&cfg, seed, ptn_sample::action_noise_seed(seed))?;
        Actor {
            transport,
            collector,
            current: None,
            pacer: Pacer::new(sync_wait),
            tag: Tag {
                registration,
                sequence: 0,
            },
        }
        .work(steps)
    })
}

/// The loop's state.
struct Actor<T> {
    transport: T,
    collector: Collector,
    /// The weights version it acts with, once it has one.
    current: Option<u64>,
    pacer: Pacer,
    /// The next segment's registration and sequence number.
    tag: Tag,
}

impl<T: Transport> Actor<T> {
    /// The actor's loop, until the learner is lost.
    fn work(mut self, steps: usize) -> Result<()> {
        loop {
            self.adopt()?;
            if self.current.is_none() {
                if let Woke::Lost = self.transport.wait(None)? {
                    return Ok(());
                }
                continue;
            }
            let wait = self.pacer.wait();
            if !wait.is_zero() {
                if !self.await_newer(Instant::now() + wait)? {
                    return Ok(());
                }
                continue;
            }
            let segment = self.collector.collect(steps)?;
            if !self.transport.send(segment, self.tag)? {
                return Ok(());
            }
            self.tag.sequence += 1;
            self.pacer.sent();
        }
    }

    /// Adopts the newest weights waiting, if newer; says whether it did.
    fn adopt(&mut self) -> Result<bool> {
        let Some((version, contents)) = self.transport.newer(self.current)? else {
            return Ok(false);
        };
        self.collector.set_weights(version, &contents)?;
        self.current = Some(version);
        self.pacer.adopted(version, Instant::now());
        Ok(true)
    }

    /// Waits for newer weights until `deadline`, then carries on with the old ones; `false`
    /// once the learner is lost.
    fn await_newer(&mut self, deadline: Instant) -> Result<bool> {
        while !self.adopt()? {
            match self.transport.wait(Some(deadline))? {
                Woke::Weights => {}
                Woke::Deadline => {
                    self.pacer.timed_out();
                    break;
                }
                Woke::Lost => return Ok(false),
            }
        }
        Ok(true)
    }
}
