//! The evaluator's engine, which knows nothing of gRPC: the current weights, the limits on what
//! one query may ask for, and the queries themselves (act, evaluate, status).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant, SystemTime};

use ptn_model::checkpoint;
use ptn_plan::agent::{Acted, Agent, TestPolicy};
use ptn_tasks::{Episode, TaskId};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Bounds on a single query, so that no request can take the service down.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Observations in one `Act`.
    pub max_rows: usize,
    pub max_depth: usize,
    pub max_branches: usize,
    /// b^d of one observation's tree.
    pub max_leaves: u128,
    /// rows × b^d of one `Act`.
    pub max_batch_leaves: u128,
    pub max_episodes: u32,
    /// Evaluations running at once.
    pub max_jobs: u32,
    /// Leaves being planned across all `Act` calls at once (rows count one leaf each under
    /// the model-free policies): above one call's largest, so that a small call still goes
    /// through beside a large one, but below two large ones.
    pub max_leaves_in_flight: u128,
    /// How long an `Evaluate` stream waits for its client to take the next message before
    /// the client is taken to be gone (connected, reading nothing) and its job is stopped.
    pub reader_patience: std::time::Duration,
}

/// Rows × leaves planned in one piece of an `Act`: between pieces the call checks whether it
/// was cancelled (its client went away or its deadline passed).
const PIECE_LEAVES: usize = 1 << 16;

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_rows: 4096,
            max_depth: 8,
            max_branches: 64,
            max_leaves: 4096,
            max_batch_leaves: 1 << 20,
            max_episodes: 1000,
            max_jobs: 2,
            max_leaves_in_flight: 3 << 19,
            reader_patience: std::time::Duration::from_secs(60),
        }
    }
}

/// Why a query was refused; each maps to one gRPC status.
#[derive(Debug)]
pub enum EngineError {
    /// The request is malformed or asks for more than the limits allow (names the field).
    Invalid(String),
    /// No weights are loaded yet.
    Unavailable(String),
    /// Too many evaluations are running.
    Exhausted(String),
    Cancelled(String),
    Internal(String),
}

/// An agent that several queries read at once.
pub struct SharedAgent(pub Agent);

// SAFETY: after loading, an Agent's tensors are only read: every query runs forward passes
// under no_grad and writes nothing into the network or the normaliser, and libtorch supports
// concurrent reads of the same tensors from several threads. `Tensor` is not marked Sync
// only because it may be mutated in place, which no path through SharedAgent does.
unsafe impl Sync for SharedAgent {}

/// How [`Engine::install_next`] took weights of the followed run.
#[derive(Debug, PartialEq)]
pub enum Installed {
    /// The first weights, or a version at least as new as those in use.
    Next,
    /// A version older than the one it `replaced`.
    Earlier { replaced: u64 },
}

pub struct Engine {
    agent: RwLock<Option<Arc<SharedAgent>>>,
    pub limits: Limits,
    started: Instant,
    queries: AtomicU64,
    running: AtomicU32,
    /// Leaves of the `Act` calls being planned now.
    leaves_in_flight: AtomicU64,
}

/// A share of the bound on leaves in flight, given back when the call ends, however it ends.
struct Reserved<'a> {
    in_flight: &'a AtomicU64,
    leaves: u64,
}

impl Drop for Reserved<'_> {
    fn drop(&mut self) {
        self.in_flight.fetch_sub(self.leaves, Ordering::SeqCst);
    }
}

/// Frees an evaluation slot when the job ends, however it ends.
pub struct JobSlot(Arc<Engine>);

impl Drop for JobSlot {
    fn drop(&mut self) {
        self.0.running.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A snapshot for `Status`.
pub struct Status {
    pub agent: Option<Arc<SharedAgent>>,
    pub uptime: Duration,
    pub queries: u64,
    pub running: u32,
}

impl Engine {
    pub fn new(limits: Limits) -> Engine {
        Engine {
            agent: RwLock::new(None),
            limits,
            started: Instant::now(),
            queries: AtomicU64::new(0),
            running: AtomicU32::new(0),
            leaves_in_flight: AtomicU64::new(0),
        }
    }

    /// Takes `leaves` of the bound on leaves in flight, or refuses the call: for now when
    /// other calls hold the rest, for good when the call alone is past the bound.
    fn reserve(&self, leaves: u64) -> Result<Reserved<'_>, EngineError> {
        let bound = self.limits.max_leaves_in_flight.min(u64::MAX as u128) as u64;
        if leaves > bound {
            return Err(EngineError::Invalid(format!(
                "this call's {leaves} tree leaves are more than the {bound} this evaluator \
                 plans at once (--max-leaves-in-flight): send fewer rows or a smaller tree"
            )));
        }
        self.leaves_in_flight
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |now| {
                now.checked_add(leaves).filter(|total| *total <= bound)
            })
            .map_err(|now| {
                EngineError::Exhausted(format!(
                    "{now} tree leaves are being planned; this call's {leaves} would pass the \
                     bound of {bound}; try again later"
                ))
            })?;
        Ok(Reserved {
            in_flight: &self.leaves_in_flight,
            leaves,
        })
    }

    /// Makes `agent` the one later queries use; queries already running keep theirs.
    pub fn install(&self, agent: Agent) {
        tracing::info!(version = agent.version, source = %agent.source.display(), task = %agent.cfg.env, "weights loaded");
        *self.agent.write().expect("agent lock") = Some(Arc::new(SharedAgent(agent)));
    }

    /// Installs `agent` as the next weights of the run being followed, unless they are of
    /// another task or algorithm than the weights in use: callers sized for one task's
    /// observations would get another's actions (Hopper-v4 and InvertedDoublePendulum-v4
    /// are both 11 wide) without a word. A new run needs a new evaluator. Weights of an
    /// earlier version are installed with a warning, since the served policy just got worse.
    pub fn install_next(&self, agent: Agent) -> Result<Installed, String> {
        let mut installed = Installed::Next;
        if let Ok(current) = self.current() {
            let (now, next) = (&current.0.cfg, &agent.cfg);
            if (now.env, now.algo) != (next.env, next.algo) {
                return Err(format!(
                    "the followed weights are now {} {} (version {}), this evaluator serves {} \
                     {}; kept those; restart the evaluator to serve the new run",
                    next.env, next.algo, agent.version, now.env, now.algo
                ));
            }
            if agent.version < current.0.version {
                tracing::warn!(
                    "the followed weights went back from version {} to {}: the learner resumed \
                     an earlier checkpoint, or a new run of {} {} took its place; serving them",
                    current.0.version,
                    agent.version,
                    next.env,
                    next.algo
                );
                installed = Installed::Earlier {
                    replaced: current.0.version,
                };
            }
        }
        self.install(agent);
        Ok(installed)
    }

    /// Whether `cols`-wide observations fit the loaded weights: checked before a request's
    /// matrix is converted, so a wrong width costs no conversion of it.
    pub fn check_width(&self, cols: usize) -> Result<(), EngineError> {
        check_width(&self.current()?.0, cols)
    }

    pub fn current(&self) -> Result<Arc<SharedAgent>, EngineError> {
        self.agent
            .read()
            .expect("agent lock")
            .clone()
            .ok_or_else(|| EngineError::Unavailable("no weights loaded yet".into()))
    }

    /// Fills in what the weights decide (γ) and checks the policy against the model and limits.
    fn resolve(
        &self,
        agent: &Agent,
        policy: TestPolicy,
        rows: usize,
    ) -> Result<TestPolicy, EngineError> {
        let TestPolicy::Tree(mut params) = policy else {
            return Ok(policy);
        };
        let l = &self.limits;
        if !agent.can_plan() {
            return Err(EngineError::Invalid(format!(
                "policy.tree: the loaded {} model has no transition model to plan with; use mean or sample",
                agent.cfg.algo
            )));
        }
        if !(1..=l.max_depth).contains(&params.depth) {
            return Err(EngineError::Invalid(format!(
                "policy.tree.depth must lie in 1..={}, got {}",
                l.max_depth, params.depth
            )));
        }
        if !(1..=l.max_branches).contains(&params.branches) {
            return Err(EngineError::Invalid(format!(
                "policy.tree.branches must lie in 1..={}, got {}",
                l.max_branches, params.branches
            )));
        }
        let leaves = params.leaves();
        if leaves > l.max_leaves {
            return Err(EngineError::Invalid(format!(
                "policy.tree: branches^depth = {}^{} = {leaves} leaves exceeds the limit of {}",
                params.branches, params.depth, l.max_leaves
            )));
        }
        if leaves * rows as u128 > l.max_batch_leaves {
            return Err(EngineError::Invalid(format!(
                "observations: {rows} rows × {leaves} leaves exceeds the limit of {} leaves per call",
                l.max_batch_leaves
            )));
        }
        params.gamma = agent.cfg.gamma;
        Ok(TestPolicy::Tree(params))
    }

    /// Actions for `rows` raw observations (already checked to be finite and `obs_dim` wide
    /// against `expected_dim`, which must match the loaded weights). Planned in pieces of
    /// about [`PIECE_LEAVES`] leaves, stopping between them once `cancel` is set; a call of
    /// more than one piece draws its noise piece by piece (deterministic for a seed, as
    /// every call is).
    pub fn act(
        &self,
        obs: &[f64],
        cols: usize,
        policy: TestPolicy,
        seed: u64,
        cancel: &AtomicBool,
    ) -> Result<(Acted, u64), EngineError> {
        let agent = self.current()?;
        let agent = &agent.0;
        check_width(agent, cols)?;
        let rows = obs.len() / cols;
        if rows == 0 || rows > self.limits.max_rows {
            return Err(EngineError::Invalid(format!(
                "observations: rows must lie in 1..={}, got {rows}",
                self.limits.max_rows
            )));
        }
        let policy = self.resolve(agent, policy, rows)?;
        let leaves = match &policy {
            TestPolicy::Tree(params) => params.leaves() as usize,
            TestPolicy::Mean | TestPolicy::Sample => 1,
        };
        let _reserved = self.reserve((rows * leaves) as u64)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let piece_rows = (PIECE_LEAVES / leaves).max(1);
        let mut acted = Acted::default();
        for (i, piece) in obs.chunks(piece_rows * cols).enumerate() {
            if cancel.load(Ordering::Relaxed) {
                return Err(EngineError::Cancelled(format!(
                    "cancelled after {} of {rows} observations",
                    i * piece_rows
                )));
            }
            let part = agent
                .act(piece, &policy, &mut rng)
                .map_err(|e| EngineError::Internal(format!("{e:#}")))?;
            acted.append(part);
        }
        self.queries.fetch_add(1, Ordering::Relaxed);
        Ok((acted, agent.version))
    }

    /// Leaves being planned now.
    pub fn leaves_in_flight(&self) -> u64 {
        self.leaves_in_flight.load(Ordering::SeqCst)
    }

    /// Checks an evaluation request and takes a job slot for it.
    pub fn start_evaluation(
        self: &Arc<Self>,
        task: TaskId,
        episodes: u32,
        policy: TestPolicy,
    ) -> Result<(Arc<SharedAgent>, TestPolicy, JobSlot), EngineError> {
        let agent = self.current()?;
        if task != agent.0.cfg.env {
            return Err(EngineError::Invalid(format!(
                "task: the loaded weights are for {}, not {task}",
                agent.0.cfg.env
            )));
        }
        if episodes == 0 || episodes > self.limits.max_episodes {
            return Err(EngineError::Invalid(format!(
                "episodes must lie in 1..={}, got {episodes}",
                self.limits.max_episodes
            )));
        }
        let policy = self.resolve(&agent.0, policy, (episodes as usize).min(8))?;
        let running = self.running.fetch_add(1, Ordering::SeqCst);
        let slot = JobSlot(self.clone());
        if running >= self.limits.max_jobs {
            return Err(EngineError::Exhausted(format!(
                "{} evaluations are running, the limit; try again later",
                self.limits.max_jobs
            )));
        }
        self.queries.fetch_add(1, Ordering::Relaxed);
        Ok((agent, policy, slot))
    }

    /// The counters in the Prometheus text format (a scrape is not counted as a query).
    pub fn metrics(&self) -> String {
        let agent = self.agent.read().expect("agent lock").clone();
        ptn_metrics::Exposition::new()
            .gauge(
                "ptn_evaluator_weights_loaded",
                "1 once weights are loaded and queries are answered.",
                agent.is_some() as u8 as f64,
            )
            .gauge(
                "ptn_evaluator_weights_version",
                "Training iteration of the weights served (0 before any).",
                agent.map_or(0, |a| a.0.version) as f64,
            )
            .counter(
                "ptn_evaluator_queries_total",
                "Act, Evaluate and Status calls answered.",
                self.queries.load(Ordering::Relaxed) as f64,
            )
            .gauge(
                "ptn_evaluator_evaluations_running",
                "Evaluate jobs running now.",
                self.running.load(Ordering::SeqCst) as f64,
            )
            .gauge(
                "ptn_evaluator_leaves_in_flight",
                "Tree leaves of the Act calls being planned now.",
                self.leaves_in_flight() as f64,
            )
            .gauge(
                "ptn_evaluator_uptime_seconds",
                "Seconds since the service started.",
                self.started.elapsed().as_secs_f64(),
            )
            .finish()
    }

    pub fn status(&self) -> Status {
        self.queries.fetch_add(1, Ordering::Relaxed);
        Status {
            agent: self.agent.read().expect("agent lock").clone(),
            uptime: self.started.elapsed(),
            queries: self.queries.load(Ordering::Relaxed),
            running: self.running.load(Ordering::SeqCst),
        }
    }
}

/// Runs an evaluation job to the end or until `cancel` is set, reporting each episode.
pub fn run_evaluation(
    agent: &Agent,
    episodes: u32,
    seed: u64,
    policy: &TestPolicy,
    cancel: &AtomicBool,
    progress: impl FnMut(usize, &Episode),
) -> Result<Vec<Episode>, EngineError> {
    agent
        .evaluate(episodes as usize, seed, policy, cancel, progress)
        .map_err(|e| {
            if cancel.load(Ordering::Relaxed) {
                EngineError::Cancelled(format!("{e:#}"))
            } else {
                EngineError::Internal(format!("{e:#}"))
            }
        })
}

/// The checkpoint a weights source currently points at: a file is itself; a run folder's
/// is the one its `checkpoints/latest` names.
fn resolve_source(source: &Path) -> anyhow::Result<(PathBuf, Option<SystemTime>)> {
    let file = checkpoint::resolve(source)?;
    let modified = std::fs::metadata(&file).and_then(|m| m.modified()).ok();
    Ok((file, modified))
}

/// Loads the weights at `source` now.
pub fn load(engine: &Engine, source: &Path) -> anyhow::Result<()> {
    let (file, _) = resolve_source(source)?;
    engine.install(Agent::load(&file)?);
    Ok(())
}

/// Follows a learner's weights stream: each published version is loaded as it arrives; the
/// connection is retried with back-off while the learner is away.
pub async fn follow_learner(
    engine: Arc<Engine>,
    endpoint: tonic::transport::Endpoint,
    auth: ptn_transport::BearerToken,
) {
    use ptn_proto::learner_client::LearnerClient;
    let url = endpoint.uri().to_string();
    let mut backoff = Duration::from_millis(200);
    let mut reported: Option<String> = None;
    loop {
        let session = async {
            let channel = endpoint.connect().await?;
            let mut client = LearnerClient::with_interceptor(channel, auth.clone())
                .max_decoding_message_size(256 << 20);
            let request = ptn_proto::WatchWeightsRequest {
                protocol: ptn_proto::Protocol::V1 as i32,
            };
            let mut stream = client.watch_weights(request).await?.into_inner();
            while let Some(w) = stream.message().await? {
                let source = PathBuf::from(&url);
                let loaded = tokio::task::spawn_blocking(move || -> anyhow::Result<Agent> {
                    let contents = checkpoint::from_bytes(&w.safetensors, "published weights")?;
                    let cfg: ptn_model::Config = toml_config(&contents)?;
                    Agent::from_contents(cfg, w.version, source, &contents)
                })
                .await?;
                match loaded.map(|agent| engine.install_next(agent)) {
                    Ok(Ok(_)) => {
                        // Following again: the next failure is news.
                        reported = None;
                    }
                    Ok(Err(refused)) => tracing::error!(%url, "{refused}"),
                    Err(err) => tracing::warn!("cannot load published weights: {err:#}"),
                }
            }
            Ok::<(), anyhow::Error>(())
        };
        match session.await {
            Ok(()) => {
                backoff = Duration::from_millis(200);
                reported = None;
            }
            // Said once per distinct failure (not on every retry), and loudly where no retry helps.
            Err(err) => {
                let text = format!("{err:#}");
                if reported.as_ref() != Some(&text) {
                    let code = err.downcast_ref::<tonic::Status>().map(|s| s.code());
                    if code == Some(tonic::Code::Unauthenticated) {
                        tracing::error!(%url, "the learner refused the weights stream: {text}; check --token-file or PTN_TOKEN");
                    } else if code == Some(tonic::Code::Unimplemented) {
                        tracing::error!(%url, "the address does not serve a PTN learner ({text}); check --learner");
                    } else {
                        tracing::warn!(%url, "cannot follow the learner's weights ({text}); retrying");
                    }
                    reported = Some(text);
                }
            }
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

fn toml_config(contents: &checkpoint::Contents) -> anyhow::Result<ptn_model::Config> {
    ptn_model::Config::from_saved(contents.meta("config")?)
}

/// Follows the weights a run publishes: polls `source` and loads each new checkpoint.
/// Unreadable checkpoints are reported and skipped; the previous weights stay in use.
pub async fn follow(engine: Arc<Engine>, source: PathBuf, every: Duration) {
    let mut seen: Option<(PathBuf, Option<SystemTime>)> = None;
    // Said once each time it changes: a run not started yet waits quietly, a source that
    // breaks after serving is warned about (the last weights loaded stay served).
    let mut unreadable: Option<String> = None;
    loop {
        match resolve_source(&source) {
            Ok(current) if seen.as_ref() != Some(&current) => {
                let file = current.0.clone();
                let loaded = tokio::task::spawn_blocking(move || Agent::load(&file)).await;
                match loaded {
                    Ok(Ok(agent)) => {
                        if let Err(refused) = engine.install_next(agent) {
                            tracing::error!(file = %current.0.display(), "{refused}");
                        }
                    }
                    Ok(Err(err)) => {
                        tracing::warn!(file = %current.0.display(), "cannot load weights: {err:#}")
                    }
                    Err(err) => tracing::warn!("weights loader failed: {err}"),
                }
                seen = Some(current);
            }
            Ok(_) => unreadable = None,
            Err(err) => {
                let said = format!("{err:#}");
                if unreadable.as_ref() != Some(&said) {
                    if seen.is_some() {
                        tracing::warn!(source = %source.display(), "the followed weights cannot be read, the last loaded stay served: {said}");
                    } else {
                        tracing::info!(source = %source.display(), "no weights to serve yet: {said}");
                    }
                    unreadable = Some(said);
                }
            }
        }
        tokio::time::sleep(every).await;
    }
}

fn check_width(agent: &Agent, cols: usize) -> Result<(), EngineError> {
    if cols == agent.obs_dim() {
        return Ok(());
    }
    Err(EngineError::Invalid(format!(
        "observations: {} has {}-wide observations, got {cols} columns",
        agent.cfg.env,
        agent.obs_dim()
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ptn_model::config::Algo;

    fn zoo(file: &str) -> Agent {
        let grid = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/reproduce/zoo");
        Agent::load(&grid.join(file)).unwrap()
    }

    #[test]
    fn a_call_past_the_bound_on_leaves_in_flight_is_invalid_not_told_to_wait() {
        let engine = Engine::new(Limits {
            max_leaves_in_flight: 10,
            ..Limits::default()
        });
        let held = engine.reserve(6).unwrap();
        assert!(matches!(engine.reserve(5), Err(EngineError::Exhausted(_))));
        match engine.reserve(11) {
            Err(EngineError::Invalid(said)) => {
                assert!(said.contains("--max-leaves-in-flight"), "{said}")
            }
            _ => panic!("a call no wait could let through"),
        }
        drop(held);
        assert!(engine.reserve(10).is_ok());
    }

    #[test]
    fn a_followed_run_cannot_turn_into_another_task_or_algorithm_and_going_back_is_told() {
        let engine = Engine::new(Limits::default());
        let mut first = zoo("Hopper-v4-ptn-s0.safetensors");
        first.version = 10;
        assert_eq!(engine.install_next(first), Ok(Installed::Next));
        // The same observation width, another task's actions.
        let err = engine
            .install_next(zoo("InvertedDoublePendulum-v4-ptn-s0.safetensors"))
            .unwrap_err();
        assert!(
            err.contains("now InvertedDoublePendulum-v4 ptn")
                && err.contains("serves Hopper-v4 ptn"),
            "{err}"
        );
        let err = engine
            .install_next(zoo("Hopper-v4-ppn-s0.safetensors"))
            .unwrap_err();
        assert!(err.contains("now Hopper-v4 ppn"), "{err}");
        let kept = engine.current().unwrap();
        assert_eq!(
            (kept.0.cfg.env, kept.0.cfg.algo),
            (TaskId::Hopper, Algo::Ptn)
        );
        // Later weights of the same kind go in, and earlier ones too, said to be earlier.
        let at = |version| {
            let mut agent = zoo("Hopper-v4-ptn-s1.safetensors");
            agent.version = version;
            agent
        };
        assert_eq!(engine.install_next(at(20)), Ok(Installed::Next));
        assert_eq!(
            engine.install_next(at(19)),
            Ok(Installed::Earlier { replaced: 20 })
        );
        assert_eq!(
            engine.install_next(at(19)),
            Ok(Installed::Next),
            "the same version"
        );
        assert_eq!(
            engine.install_next(zoo("Hopper-v4-ptn-s1.safetensors")),
            Ok(Installed::Next)
        );
        assert!(
            engine
                .current()
                .unwrap()
                .0
                .source
                .ends_with("Hopper-v4-ptn-s1.safetensors")
        );
    }
}
