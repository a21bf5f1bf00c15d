//! `ptn train`: PPO, PPN or PTN on one task, in one process, with progress output, logs,
//! checkpoints and the learning curve in a run folder.

use ptn_process::out;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use ptn_model::{Algo, Config};
use ptn_train::{IterationReport, RunDir, Trainer};

#[derive(Parser)]
pub struct Args {
    /// Task, as Gymnasium names it.
    #[arg(long)]
    env: Option<String>,
    /// ppo, ppn or ptn.
    #[arg(long)]
    algo: Option<String>,
    /// Training depth d (ppn, ptn).
    #[arg(long)]
    depth: Option<usize>,
    // Bounded as TOML's integers are, so the run's saved configuration can hold them.
    #[arg(long, value_parser = clap::value_parser!(u64).range(..=i64::MAX as u64))]
    seed: Option<u64>,
    /// Environment steps of the run (total_steps).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=i64::MAX as u64))]
    steps: Option<u64>,
    /// TOML file of settings (see `ptn train --print-config` for every key and its default).
    #[arg(long, value_parser = crate::existing_file)]
    config: Option<PathBuf>,
    /// Override one setting, `key=value` (repeatable), e.g. `--set learning_rate=1e-4`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Folder of this run (default: a new folder under --runs).
    #[arg(long, conflicts_with = "resume")]
    run_dir: Option<PathBuf>,
    /// Where new run folders go.
    #[arg(long, default_value = "runs", conflicts_with_all = ["resume", "run_dir"])]
    runs: PathBuf,
    /// Continue the run in this folder from its latest checkpoint (--set may extend total_steps).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// With --run-dir: resume the run there if it has a checkpoint, else start it (for a
    /// service that is restarted).
    #[arg(long, requires = "run_dir", conflicts_with = "resume")]
    resume_if_exists: bool,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Run as a learner with this many local actor processes over gRPC (0: one process).
    /// The run's num_envs environments are split evenly between them.
    #[arg(long, default_value_t = 0)]
    actors: usize,
    /// Serve actors on this address (actors elsewhere join with `ptn actor --learner`);
    /// implied as 127.0.0.1 with a free port when --actors is given.
    #[arg(long, value_parser = ptn_transport::parse_listen)]
    listen: Option<std::net::SocketAddr>,
    /// sync (the paper's algorithm: iteration v learns only from weights v; the default) or
    /// async.
    #[arg(long, value_parser = ["sync", "async"])]
    mode: Option<String>,
    /// Asynchronous mode: oldest weights version a segment may come from, in versions back
    /// (default 1).
    #[arg(long)]
    max_staleness: Option<u64>,
    /// Synchronous mode: how long an actor waits for the next version before collecting
    /// more with the old one (milliseconds; default 30 000).
    #[arg(long)]
    sync_wait_ms: Option<u32>,
    /// File holding the shared secret every RPC must carry (else PTN_TOKEN, else none).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Data plane of the local actors: shm (iceoryx2 shared memory, the default) or grpc. The
    /// learner also serves gRPC for actors on other hosts.
    #[arg(long, value_parser = ["shm", "grpc"])]
    transport: Option<String>,
    /// Serve the learner's counters in the Prometheus text format on this address
    /// (`GET /metrics`; with --actors or --listen).
    #[arg(long, value_parser = ptn_transport::parse_listen)]
    metrics_listen: Option<std::net::SocketAddr>,
    /// Seconds an actor's registration lasts without a segment or heartbeat (default 10):
    /// an actor silent that long is dropped and must register again.
    #[arg(long)]
    lease_seconds: Option<f64>,
    #[command(flatten)]
    tls: ptn_transport::tls::ServerTls,
}

impl Args {
    /// The first given flag that only a learner serving actors uses.
    fn learner_only_flag(&self) -> Option<&'static str> {
        [
            ("--mode", self.mode.is_some()),
            ("--max-staleness", self.max_staleness.is_some()),
            ("--sync-wait-ms", self.sync_wait_ms.is_some()),
            ("--token-file", self.token_file.is_some()),
            ("--transport", self.transport.is_some()),
            ("--metrics-listen", self.metrics_listen.is_some()),
            ("--lease-seconds", self.lease_seconds.is_some()),
            ("--tls-cert", self.tls.tls_cert.is_some()),
        ]
        .into_iter()
        .find_map(|(flag, given)| given.then_some(flag))
    }

    /// The settings the dedicated flags give, as `--set` items.
    fn flag_settings(&self) -> Vec<(&'static str, String)> {
        [
            ("env", self.env.as_ref().map(|v| format!("\"{v}\""))),
            ("algo", self.algo.as_ref().map(|v| format!("\"{v}\""))),
            ("depth", self.depth.map(|v| v.to_string())),
            ("seed", self.seed.map(|v| v.to_string())),
            ("total_steps", self.steps.map(|v| v.to_string())),
        ]
        .into_iter()
        .filter_map(|(k, v)| v.map(|v| (k, v)))
        .collect()
    }

    /// Whether a `--set` item gives `key`.
    fn sets(&self, key: &str) -> bool {
        self.overrides
            .iter()
            .any(|item| ptn_model::config::override_key(item) == key)
    }

    /// A setting given both by its flag and by `--set`, which would leave one silently unused.
    fn conflicting_setting(&self) -> Option<&'static str> {
        self.flag_settings()
            .into_iter()
            .find_map(|(key, _)| self.sets(key).then_some(key))
    }

    /// The folder of a new run: `--run-dir`, or a new one under `--runs`. With
    /// `--resume-if-exists`, a run folder that holds no checkpoint (its run died before the
    /// first, or never started) is emptied first, once everything else has been checked.
    fn new_run_dir(&self, cfg: &Config) -> Result<RunDir> {
        let Some(dir) = &self.run_dir else {
            return RunDir::create_under(&self.runs, cfg);
        };
        if self.resume_if_exists && dir.join("config.toml").is_file() {
            RunDir::clear_unstarted(dir)?;
            ptn_process::note!(
                "{} held a run that stopped before its first checkpoint; starting it over",
                dir.display()
            );
        }
        RunDir::create(dir)
    }

    /// The configuration this command runs with: the resumed run's, or a new one from
    /// `--config`, each with the overrides.
    fn config(&self) -> Result<Config> {
        match &self.resume {
            Some(dir) => RunDir::open(dir)?.resumed_config(&self.overrides()),
            None => Config::load(self.config.as_deref(), &self.overrides()),
        }
    }

    /// `--set` overrides, then the dedicated flags.
    fn overrides(&self) -> Vec<String> {
        let mut all = self.overrides.clone();
        all.extend(
            self.flag_settings()
                .into_iter()
                .map(|(k, v)| format!("{k}={v}")),
        );
        all
    }
}

pub fn run(mut args: Args) -> Result<()> {
    crate::stop_on_signals();
    if let Some(key) = args.conflicting_setting() {
        let flag = if key == "total_steps" { "steps" } else { key };
        anyhow::bail!("--{flag} and --set {key}=… both set {key}; give one");
    }
    if args.resume_if_exists
        && let Some(dir) = &args.run_dir
        && RunDir::has_checkpoint(dir)
    {
        args.resume = args.run_dir.take();
    }
    if let (Some(dir), Some(config)) = (&args.resume, &args.config) {
        // A service restarted with its first command line resumes with the run's settings.
        ptn_process::note!(
            "note: resuming {}: its config.toml holds the run's settings; --config {} is not \
             read (give a change with --set)",
            dir.display(),
            config.display()
        );
    }
    let cfg = args.config()?;
    if cfg.algo == Algo::Ppo {
        // A new PPO run's depth other than the default came from the user: a flag, or the
        // --config file (a resumed run's saved depth is its own, from before this check).
        let flag = if args.depth.is_some() {
            Some("--depth".to_owned())
        } else if args.sets("depth") {
            Some("--set depth".to_owned())
        } else if let Some(file) = args.config.as_ref().filter(|_| args.resume.is_none()) {
            (cfg.depth != Config::default().depth)
                .then(|| format!("depth = {} in {}", cfg.depth, file.display()))
        } else {
            None
        };
        if let Some(flag) = flag {
            anyhow::bail!("{flag} is PPN's and PTN's training depth; PPO has none");
        }
    }
    if args.actors == 0 && args.listen.is_some() && args.transport.is_some() {
        anyhow::bail!(
            "--transport is the data plane of the local actors (--actors N); actors that join \
             choose theirs (`ptn actor --transport`)"
        );
    }
    // The configuration this command would run with, resumed or new, with or without actors,
    // once the command line is checked as the run checks it.
    let print_config = |cfg: &Config| -> Result<()> {
        std::io::stdout().write_all(cfg.to_toml().as_bytes())?;
        Ok(())
    };
    if args.actors > 0 || args.listen.is_some() {
        let learner = LearnerPlan::of(&args, cfg)?;
        if args.print_config {
            return print_config(&learner.cfg);
        }
        ptn_process::init_logging();
        return run_distributed(args, learner);
    }
    if let Some(flag) = args.learner_only_flag() {
        anyhow::bail!("{flag} applies to a learner serving actors (--actors N or --listen ADDR)");
    }
    // Before the run folder is made.
    ptn_sample::check_envs(cfg.num_envs)?;
    if args.print_config {
        return print_config(&cfg);
    }
    // For the run's warnings (skipped steps, a figure not drawn).
    ptn_process::init_logging();
    let trainer = match &args.resume {
        Some(dir) => {
            let trainer = Trainer::resume(RunDir::open(dir)?, &args.overrides())?;
            announce_resume(dir, &trainer);
            trainer
        }
        None => {
            let run = args.new_run_dir(&cfg)?;
            Trainer::new(cfg, run)?
        }
    };
    let train =
        |trainer: &mut Trainer, report: &mut dyn FnMut(&IterationReport)| trainer.train(report);
    let trainer = with_progress(trainer, train)?;
    finish(&trainer)
}

/// A learner's options and its run's settings, from a command line checked as the run
/// checks it (so that `--print-config` refuses what the run would).
struct LearnerPlan {
    opts: ptn_learner::Options,
    /// The local actors' data plane.
    transport: String,
    cfg: Config,
}

impl LearnerPlan {
    fn of(args: &Args, cfg: Config) -> Result<LearnerPlan> {
        let asynchronous = args.mode.as_deref() == Some("async");
        if asynchronous && args.sync_wait_ms.is_some() {
            anyhow::bail!(
                "--sync-wait-ms applies to --mode sync; asynchronous actors pace themselves by the weights versions"
            );
        }
        let mode = if asynchronous {
            ptn_learner::Mode::Async {
                max_staleness: args.max_staleness.unwrap_or(1),
            }
        } else {
            ptn_learner::Mode::Sync
        };
        let transport = args.transport.clone().unwrap_or_else(|| "shm".into());
        if transport == "shm" && args.actors > ptn_transport::shm::MAX_ACTORS {
            anyhow::bail!(
                "--actors {} over shared memory: it takes at most {} actors on one host; use --transport grpc",
                args.actors,
                ptn_transport::shm::MAX_ACTORS
            );
        }
        if args.actors > 0 && args.tls.tls_cert.is_some() {
            anyhow::bail!(
                "--actors starts local actors on loopback, which TLS does not protect; serve TLS \
                 (--tls-cert) to actors on other hosts, started there with `ptn actor`"
            );
        }
        let lease = match args.lease_seconds {
            None => ptn_learner::registry::DEFAULT_LEASE,
            Some(s) if s.is_finite() && (0.5..=3600.0).contains(&s) => Duration::from_secs_f64(s),
            Some(s) => anyhow::bail!("--lease-seconds must lie in 0.5..=3600, got {s}"),
        };
        let token =
            ptn_transport::load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
        let opts = ptn_learner::Options {
            listen: args
                .listen
                .unwrap_or_else(|| "127.0.0.1:0".parse().expect("address")),
            mode,
            sync_wait_ms: args.sync_wait_ms.unwrap_or(30_000),
            token,
            max_message_mib: 64,
            shm: transport == "shm",
            metrics_listen: args.metrics_listen,
            lease,
            tls: args.tls.clone(),
        };
        let num_envs = cfg.num_envs;
        if args.actors > 0 && !num_envs.is_multiple_of(args.actors) {
            anyhow::bail!(
                "num_envs ({num_envs}) must be a multiple of --actors ({})",
                args.actors
            );
        }
        if args.actors > 0 && num_envs / args.actors > ptn_segment::MAX_COLLECTOR_ENVS {
            anyhow::bail!(
                "num_envs ({num_envs}) over --actors ({}) gives each actor more than {} environments; use more actors",
                args.actors,
                ptn_segment::MAX_COLLECTOR_ENVS
            );
        }
        // Its own actors would be refused at registration and restarted without end.
        if args.actors > 0 && transport == "grpc" {
            let limit = (opts.max_message_mib << 20) as u64;
            let each = num_envs / args.actors;
            if let Some(reason) = ptn_learner::service::past_the_message_limit(&cfg, each, limit) {
                anyhow::bail!("--actors {}: {reason}", args.actors);
            }
        }
        Ok(LearnerPlan {
            opts,
            transport,
            cfg,
        })
    }
}

/// A learner serving gRPC actors: local ones it starts itself, and any that join.
fn run_distributed(args: Args, plan: LearnerPlan) -> Result<()> {
    if !matches!(plan.opts.mode, ptn_learner::Mode::Async { .. }) && args.max_staleness.is_some() {
        // A warning, not a refusal: the deploy files pass it in either mode.
        tracing::warn!(
            "--max-staleness applies to --mode async; a synchronous iteration learns only from its own version"
        );
    }
    let LearnerPlan {
        opts,
        transport,
        cfg,
    } = plan;
    let (overrides, num_envs, token) = (args.overrides(), cfg.num_envs, opts.token.clone());
    let mut actors = None;
    let result = ptn_learner::train_distributed(
        &opts,
        |source| {
            let trainer = match &args.resume {
                Some(dir) => {
                    let trainer =
                        Trainer::resume_with(RunDir::open(dir)?, &overrides, |_, _| Ok(source))?;
                    announce_resume(dir, &trainer);
                    trainer
                }
                None => Trainer::with_source(cfg.clone(), args.new_run_dir(&cfg)?, source)?,
            };
            announce(&trainer);
            Ok(trainer)
        },
        |addr| {
            ptn_process::note!("learner listening on {addr}");
            if let Some(envs_each) = num_envs.checked_div(args.actors) {
                let launch = ActorLaunch {
                    learner: format!("http://{addr}"),
                    num_envs: envs_each,
                    transport,
                    token: token.clone(),
                };
                actors = Some(LocalActors::start(launch, args.actors)?);
            }
            Ok(())
        },
        |r| {
            note_update(r);
            if r.iteration % 10 == 0 || r.iteration == r.iterations {
                let recent = r.recent_return.map_or("-".into(), |x| format!("{x:.1}"));
                ptn_process::note!(
                    "iter {}/{} | {:.0} SPS | recent return {recent} | step {}/{}",
                    r.iteration,
                    r.iterations,
                    r.sps,
                    r.global_step,
                    r.total_steps
                );
            }
        },
    );
    if let Some(actors) = actors {
        actors.stop();
    }
    finish(&result?)
}

/// What an iteration's update has to say beyond the progress line: the minibatch steps it
/// dropped because their gradients were not finite (a diverging loss, or segments whose
/// values overflow it), and the thread count `update_threads = 0` chose.
fn note_update(r: &IterationReport) {
    if r.skipped_steps > 0 {
        tracing::warn!(
            iteration = r.iteration,
            skipped = r.skipped_steps,
            of = r.gradient_steps,
            "minibatch steps skipped: their gradients were not finite"
        );
    }
    if let Some(choice) = &r.thread_choice {
        ptn_process::note!("{choice}");
    }
}

/// How `train --actors N` starts each of its actor processes.
struct ActorLaunch {
    learner: String,
    num_envs: usize,
    transport: String,
    token: Option<String>,
}

impl ActorLaunch {
    fn spawn(&self, index: usize) -> Result<std::process::Child> {
        let mut command = std::process::Command::new(std::env::current_exe()?);
        command.args(["actor", "--learner", &self.learner]);
        command.args(["--num-envs", &self.num_envs.to_string()]);
        command.args(["--actor-id", &format!("local-{index}")]);
        command.args(["--transport", &self.transport]);
        if let Some(t) = &self.token {
            command.env("PTN_TOKEN", t);
        }
        ptn_process::die_with_parent(&mut command);
        command.spawn().context("starting an actor process")
    }
}

/// The local actors of `train --actors N`, watched while training goes on: one that exits
/// (killed, crashed) is started again after a pause, so it costs only the segment it was
/// collecting instead of leaving synchronous iterations to wait out every actor's share.
struct LocalActors {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    watcher: std::thread::JoinHandle<()>,
}

/// The first pause before an exited actor is started again; it doubles while the actor
/// keeps exiting within a minute of its start, up to the last.
const RESTART_PAUSES: (Duration, Duration) = (Duration::from_secs(1), Duration::from_secs(30));

impl LocalActors {
    fn start(launch: ActorLaunch, count: usize) -> Result<LocalActors> {
        let mut slots: Vec<ActorSlot> = Vec::with_capacity(count);
        for index in 0..count {
            match launch.spawn(index) {
                Ok(child) => slots.push(ActorSlot {
                    child: Some(child),
                    started: Instant::now(),
                    pause: RESTART_PAUSES.0,
                    restart_at: None,
                }),
                Err(err) => {
                    end_actors(&mut slots);
                    return Err(err);
                }
            }
        }
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let watcher = std::thread::spawn({
            let stop = stop.clone();
            move || watch_actors(&launch, &mut slots, &stop)
        });
        Ok(LocalActors { stop, watcher })
    }

    /// Stops watching and ends every actor.
    fn stop(self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = self.watcher.join();
    }
}

struct ActorSlot {
    child: Option<std::process::Child>,
    started: Instant,
    pause: Duration,
    restart_at: Option<Instant>,
}

fn watch_actors(
    launch: &ActorLaunch,
    slots: &mut [ActorSlot],
    stop: &std::sync::atomic::AtomicBool,
) {
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(200));
        for (index, slot) in slots.iter_mut().enumerate() {
            if let Some(child) = &mut slot.child
                && let Ok(Some(status)) = child.try_wait()
            {
                slot.child = None;
                if ptn_model::stop::requested() || status.success() {
                    // Training is ending (Ctrl-C reaches the actors too), or the learner told
                    // the actor that the run is finished.
                    continue;
                }
                if slot.started.elapsed() >= Duration::from_secs(60) {
                    slot.pause = RESTART_PAUSES.0;
                }
                tracing::warn!(
                    "actor local-{index} exited ({status}); starting it again in {:?}",
                    slot.pause
                );
                slot.restart_at = Some(Instant::now() + slot.pause);
                slot.pause = (slot.pause * 2).min(RESTART_PAUSES.1);
            }
            if slot.restart_at.is_some_and(|at| Instant::now() >= at)
                && !ptn_model::stop::requested()
            {
                match launch.spawn(index) {
                    Ok(child) => {
                        tracing::info!("actor local-{index} started again");
                        slot.child = Some(child);
                        slot.started = Instant::now();
                        slot.restart_at = None;
                    }
                    Err(err) => {
                        tracing::error!("actor local-{index}: {err:#}; trying again");
                        slot.restart_at = Some(Instant::now() + slot.pause);
                    }
                }
            }
        }
    }
    end_actors(slots);
}

fn end_actors(slots: &mut [ActorSlot]) {
    for child in slots.iter_mut().filter_map(|s| s.child.as_mut()) {
        let _ = child.kill();
        let _ = child.wait();
    }
}

fn announce_resume(dir: &std::path::Path, trainer: &Trainer) {
    ptn_process::note!(
        "resuming {} at iteration {}, step {}",
        dir.display(),
        trainer.iteration(),
        trainer.global_step()
    );
}

/// Says what is trained and where its folder is.
fn announce(trainer: &Trainer) {
    let cfg = &trainer.cfg;
    let depth = if cfg.algo == ptn_model::Algo::Ppo {
        String::new()
    } else {
        format!("depth {}, ", cfg.depth)
    };
    let rounded = if cfg.planned_steps() == cfg.total_steps {
        String::new()
    } else {
        format!(
            " (total_steps {} in whole iterations of {})",
            cfg.total_steps, cfg.steps_per_iteration
        )
    };
    ptn_process::note!(
        "training {} on {} ({depth}seed {}) for {} steps{rounded} → {}",
        cfg.algo.to_string().to_uppercase(),
        cfg.env,
        cfg.seed,
        cfg.planned_steps(),
        trainer.run_dir().path().display()
    );
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if let Some(warning) = cfg.thread_warning(cores) {
        ptn_process::note!("warning: {warning}");
    }
}

/// Trains with a progress bar (or a line every 10 iterations without a terminal).
fn with_progress(
    mut trainer: Trainer,
    train: impl FnOnce(&mut Trainer, &mut dyn FnMut(&IterationReport)) -> Result<()>,
) -> Result<Trainer> {
    let cfg = trainer.cfg.clone();
    announce(&trainer);

    let interactive = std::io::stderr().is_terminal();
    let bar = ProgressBar::new(cfg.planned_steps());
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps | {msg} | ETA {eta}")
            .expect("valid template"),
    );
    bar.set_position(trainer.global_step());
    if !interactive {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let line = |r: &IterationReport| {
        let recent = r.recent_return.map_or("-".into(), |x| format!("{x:.1}"));
        format!(
            "iter {}/{} | {:.0} SPS | recent return {recent}",
            r.iteration, r.iterations, r.sps
        )
    };
    train(&mut trainer, &mut |r| {
        bar.suspend(|| note_update(r));
        bar.set_position(r.global_step);
        bar.set_message(line(r));
        // Without a terminal, a line every 10 iterations (and the last) shows progress in logs.
        if !interactive && (r.iteration % 10 == 0 || r.iteration == r.iterations) {
            ptn_process::note!(
                "{} | step {}/{} | {:.0} s",
                line(r),
                r.global_step,
                r.total_steps,
                r.wall_seconds
            );
        }
    })?;
    bar.finish_and_clear();
    Ok(trainer)
}

fn finish(trainer: &Trainer) -> Result<()> {
    // Whole iterations only: the step the run ends at, as the progress line counts it.
    let planned = trainer.cfg.planned_steps();
    let dir = trainer.run_dir().path();
    if ptn_model::stop::requested() && !RunDir::has_checkpoint(dir) {
        out!(
            "stopped before the first iteration ended: nothing to keep; start the run again \
             with --resume-if-exists --run-dir {}",
            dir.display()
        )?;
        return Ok(());
    }
    // The checkpoint of the step it stopped at: written now, or, for a resume stopped before
    // its next iteration ended, the one it resumed from.
    if ptn_model::stop::requested() && trainer.global_step() < planned {
        out!(
            "stopped at step {} of {planned}, its checkpoint kept; continue with --resume {}",
            trainer.global_step(),
            trainer.run_dir().path().display()
        )?;
        return Ok(());
    }
    let returns = trainer.run_dir().episode_returns()?;
    let last: Vec<f64> = returns.iter().rev().take(100).map(|(_, r)| *r).collect();
    let mean = last.iter().sum::<f64>() / last.len().max(1) as f64;
    out!(
        "done: {} steps; mean return of the last {} episodes {:.1}; run folder {}",
        trainer.global_step(),
        last.len(),
        mean,
        trainer.run_dir().path().display()
    )?;
    Ok(())
}
