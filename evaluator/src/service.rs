//! The gRPC face of the evaluator: converts and checks wire messages, runs the engine's queries
//! off the async threads, and maps refusals to gRPC statuses.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use ptn_plan::agent::{TestPolicy, mean_std};
use ptn_plan::planner::{Backup, TreeParams};
use ptn_proto::evaluator_server::Evaluator;
use ptn_proto::{
    ActRequest, ActResponse, EvaluateProgress, EvaluateRequest, EvaluateSummary, Matrix,
    StatusRequest, StatusResponse, check_protocol, policy,
};
use ptn_tasks::TaskId;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use crate::engine::{Engine, EngineError, run_evaluation};

pub struct EvaluatorService {
    engine: Arc<Engine>,
}

impl EvaluatorService {
    pub fn new(engine: Arc<Engine>) -> Self {
        EvaluatorService { engine }
    }
}

fn to_status(err: EngineError) -> Status {
    match err {
        EngineError::Invalid(m) => Status::invalid_argument(m),
        EngineError::Unavailable(m) => Status::unavailable(m),
        EngineError::Exhausted(m) => Status::resource_exhausted(m),
        EngineError::Cancelled(m) => Status::cancelled(m),
        EngineError::Internal(m) => Status::internal(m),
    }
}

/// `Act` calls of at most this many leaves (rows under the model-free policies; the paper's
/// d = 2, b = 5 tree is 25 a row) are answered on the async worker itself: a tenth of a
/// millisecond of arithmetic or less (64 rows of the mean policy took 0.03 ms in `ptn bench
/// evaluator` on a Zen 5 host, two rows of that tree about as long), cheaper than the hand-off
/// to the blocking pool (two thread wake-ups, which cost the same host's batch-64 mean policy
/// a third of its gRPC round trip), and within tokio's guidance of 10–100 µs between awaits.
/// Larger calls run on the blocking pool, where they can be cancelled between pieces.
const INLINE_LEAVES: u128 = 64;

/// The wire policy as a test policy (γ is filled in by the engine from the weights), its
/// values checked.
pub fn parse_policy(policy: Option<&ptn_proto::Policy>) -> Result<TestPolicy, Status> {
    let kind = policy
        .and_then(|p| p.kind.as_ref())
        .ok_or_else(|| Status::invalid_argument("policy is missing"))?;
    Ok(match kind {
        policy::Kind::Mean(_) => TestPolicy::Mean,
        policy::Kind::Sample(_) => TestPolicy::Sample,
        policy::Kind::Tree(t) => {
            let backup = match ptn_proto::Backup::try_from(t.backup) {
                Ok(ptn_proto::Backup::Q) => Backup::Q,
                Ok(ptn_proto::Backup::PiQ) => Backup::PiQ,
                _ => {
                    return Err(Status::invalid_argument(
                        "policy.tree.backup must be BACKUP_Q or BACKUP_PI_Q",
                    ));
                }
            };
            if !(0.0..=1.0).contains(&t.lambda) {
                return Err(Status::invalid_argument(format!(
                    "policy.tree.lambda must lie in [0, 1], got {}",
                    t.lambda
                )));
            }
            // The planner works in f32: a δ past this bound turns values infinite, and the
            // tree's argmax then answers branch 0 as if it were a plan.
            if !(0.0..=MAX_DELTA).contains(&t.delta) {
                return Err(Status::invalid_argument(format!(
                    "policy.tree.delta must lie in [0, {MAX_DELTA:e}], got {:e}",
                    t.delta
                )));
            }
            TestPolicy::Tree(TreeParams {
                depth: t.depth as usize,
                branches: t.branches as usize,
                lambda: t.lambda,
                delta: if t.delta == 0.0 { 1e-3 } else { t.delta },
                gamma: f64::NAN,
                backup,
            })
        }
    })
}

/// The largest π-Q shift a tree query may ask for (the paper's is 1e-3).
const MAX_DELTA: f64 = 1e3;

/// Sets `cancel` as soon as the client of `stream` goes away, mid-episode too (an episode of a
/// wide tree can plan for minutes before its result would find the stream closed). The watch
/// ends when the returned sender is dropped, at the end of the job, so it never keeps the
/// stream open after the last message.
fn stop_when_the_client_leaves<T: Send + 'static>(
    stream: &tokio::sync::mpsc::Sender<T>,
    cancel: Arc<AtomicBool>,
) -> tokio::sync::oneshot::Sender<()> {
    let (finished, job_done) = tokio::sync::oneshot::channel();
    let stream = stream.clone();
    tokio::spawn(async move {
        tokio::select! {
            () = stream.closed() => cancel.store(true, Ordering::Relaxed),
            _ = job_done => {}
        }
    });
    finished
}

/// Sets its flag when dropped.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

type ProgressStream = Pin<Box<dyn Stream<Item = Result<EvaluateProgress, Status>> + Send>>;

#[tonic::async_trait]
impl Evaluator for EvaluatorService {
    async fn act(&self, request: Request<ActRequest>) -> Result<Response<ActResponse>, Status> {
        let req = request.into_inner();
        check_protocol(req.protocol)?;
        let policy = parse_policy(req.policy.as_ref())?;
        let matrix = req
            .observations
            .ok_or_else(|| Status::invalid_argument("observations is missing"))?;
        let cols = matrix.cols as usize;
        self.engine.check_width(cols).map_err(to_status)?;
        let obs = matrix
            .to_f64_checked("observations", cols, self.engine.limits.max_rows)
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let leaves = match &policy {
            TestPolicy::Tree(params) => params.leaves(),
            TestPolicy::Mean | TestPolicy::Sample => 1,
        };
        let (acted, version) =
            if ((obs.len() / cols.max(1)) as u128).saturating_mul(leaves) <= INLINE_LEAVES {
                let never = AtomicBool::new(false);
                self.engine.act(&obs, cols, policy, req.seed, &never)
            } else {
                let engine = self.engine.clone();
                // Dropped with this call when its client goes away or its deadline passes (tonic
                // drops the handler), which stops the planning at its next piece.
                let cancel = CancelOnDrop(Arc::new(AtomicBool::new(false)));
                let cancelled = cancel.0.clone();
                tokio::task::spawn_blocking(move || {
                    engine.act(&obs, cols, policy, req.seed, &cancelled)
                })
                .await
                .map_err(|e| Status::internal(e.to_string()))?
            }
            .map_err(to_status)?;
        let rows = matrix.rows as usize;
        let act_dim = acted.actions.len() / rows;
        let branches = acted.root_values.len() / rows;
        let form = |m: Matrix| if req.plain_values { m.into_plain() } else { m };
        Ok(Response::new(ActResponse {
            actions: Some(form(Matrix::from_f32(rows, act_dim, &acted.actions))),
            root_actions: (branches > 0).then(|| {
                form(Matrix::from_f32(
                    rows,
                    branches * act_dim,
                    &acted.root_actions,
                ))
            }),
            root_values: (branches > 0)
                .then(|| form(Matrix::from_f32(rows, branches, &acted.root_values))),
            weights_version: version,
        }))
    }

    type EvaluateStream = ProgressStream;

    async fn evaluate(
        &self,
        request: Request<EvaluateRequest>,
    ) -> Result<Response<Self::EvaluateStream>, Status> {
        let req = request.into_inner();
        check_protocol(req.protocol)?;
        let task: TaskId = req
            .task
            .parse()
            .map_err(|e| Status::invalid_argument(format!("task: {e}")))?;
        let policy = parse_policy(req.policy.as_ref())?;
        let engine = self.engine.clone();
        // Take the slot and check everything before answering, so refusals come back as the
        // call's status rather than inside the stream.
        let (agent, policy, slot) = engine
            .start_evaluation(task, req.episodes, policy)
            .map_err(to_status)?;
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let total = req.episodes;
        let cancel = Arc::new(AtomicBool::new(false));
        let finished = stop_when_the_client_leaves(&tx, cancel.clone());
        let runtime = tokio::runtime::Handle::current();
        // A client that reads nothing for this long is taken to be gone: its job stops. Once
        // the job is stopped (for that or because the client left) nothing waits on the
        // stream any more: the episodes that finish with the last one, and the final status,
        // go only where there is room, so the slot is freed after one wait, not one a message.
        let patience = engine.limits.reader_patience;
        let stopped = cancel.clone();
        let send = move |message| {
            if stopped.load(Ordering::Relaxed) {
                return tx.try_send(message).is_ok();
            }
            match runtime.block_on(tx.send_timeout(message, patience)) {
                Ok(()) => true,
                Err(tokio::sync::mpsc::error::SendTimeoutError::Timeout(_)) => {
                    tracing::warn!(
                        "an Evaluate client read nothing for {} s: its evaluation is stopped",
                        patience.as_secs()
                    );
                    stopped.store(true, Ordering::Relaxed);
                    false
                }
                Err(tokio::sync::mpsc::error::SendTimeoutError::Closed(_)) => {
                    stopped.store(true, Ordering::Relaxed);
                    false
                }
            }
        };
        tokio::task::spawn_blocking(move || {
            let _slot = slot;
            let _finished = finished;
            let result = run_evaluation(
                &agent.0,
                total,
                req.seed,
                &policy,
                &cancel,
                |done, episode| {
                    let message = EvaluateProgress {
                        episodes_done: done as u32,
                        episodes_total: total,
                        episode: Some(ptn_proto::Episode {
                            total_reward: episode.total_reward,
                            length: episode.length as u32,
                            truncated: episode.truncated,
                        }),
                        summary: None,
                    };
                    // A closed or stalled stream stops the job (`send` sets `cancel`).
                    send(Ok(message));
                },
            );
            let last = match result {
                Ok(episodes) => {
                    let returns: Vec<f64> = episodes.iter().map(|e| e.total_reward).collect();
                    let (mean, std) = mean_std(&returns);
                    Ok(EvaluateProgress {
                        episodes_done: total,
                        episodes_total: total,
                        episode: None,
                        summary: Some(EvaluateSummary {
                            lengths: episodes.iter().map(|e| e.length as u32).collect(),
                            returns,
                            mean_return: mean,
                            std_return: std,
                            weights_version: agent.0.version,
                        }),
                    })
                }
                Err(err) => Err(to_status(err)),
            };
            send(last);
        });
        Ok(Response::new(
            Box::pin(ReceiverStream::new(rx)) as ProgressStream
        ))
    }

    async fn status(
        &self,
        request: Request<StatusRequest>,
    ) -> Result<Response<StatusResponse>, Status> {
        check_protocol(request.into_inner().protocol)?;
        let status = self.engine.status();
        let mut response = StatusResponse {
            uptime_seconds: status.uptime.as_secs_f64(),
            queries_served: status.queries,
            running_evaluations: status.running,
            ..Default::default()
        };
        if let Some(agent) = status.agent {
            let a = &agent.0;
            response.weights_version = a.version;
            response.task = a.cfg.env.name().to_owned();
            response.algo = a.cfg.algo.to_string();
            response.weights_source = a.source.display().to_string();
            response.can_plan = a.can_plan();
            response.obs_dim = a.obs_dim() as u32;
            response.act_dim = a.act_dim() as u32;
        }
        Ok(Response::new(response))
    }
}
