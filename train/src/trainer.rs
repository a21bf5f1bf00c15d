//! The trainer (Algorithm 2), in CleanRL's order: gather n steps produced by π_θ' from a
//! [`SegmentSource`], targets and K epochs of updates (the [`Updater`]), publish the new
//! weights to the source, log, evaluate, checkpoint.
//!
//! The source is where the distributed system plugs in: [`LocalCollector`] steps the
//! environments in this process (the single-process trainer); the learner service's source
//! waits for segments that actor processes send over the network.

use std::collections::VecDeque;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use ptn_tasks::Episode;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::report::{Evaluation, IterationReport};
use crate::run::RunDir;
use crate::update::Updater;
use ptn_model::checkpoint::{self, Contents};
use ptn_model::config::Config;

use ptn_plan::agent::{Agent, TestPolicy, mean_std};
use ptn_plan::planner::TreeParams;
use ptn_sample::Collector;
use ptn_segment::Segment;

/// Settings a resumed run keeps, as (key, the run's value, the other), the first that
/// `other` changes. The network's shape and its task come from the checkpoint; so do the
/// random state (a new seed or init would only mislabel the run) and the iteration count
/// (another iteration length would move the step count, the run's end and the learning-rate
/// schedule).
fn fixed_on_resume(run: &Config, other: &Config) -> Option<(String, String, String)> {
    const FIXED: [&str; 9] = [
        "env",
        "algo",
        "depth",
        "num_envs",
        "hidden_dim",
        "latent_dim",
        "weight_init",
        "seed",
        "steps_per_iteration",
    ];
    run.differences(other)
        .into_iter()
        .find(|(key, ..)| FIXED.contains(&key.as_str()))
}

/// What resuming a run starts from: its settings under the overrides, those the overrides
/// change (key, saved, new), the settings its config.toml lacked (taken from the
/// checkpoint), and the latest checkpoint itself.
pub(crate) struct Resumption {
    pub cfg: Config,
    changed: Vec<(String, String, String)>,
    taken: Vec<String>,
    contents: Contents,
    state: TrainState,
}

/// The settings `run` resumes with under `overrides`, checked as a resume checks them: the
/// settings a resumed run keeps, a config.toml edited against its checkpoint, and a
/// `total_steps` that would end before the iterations already trained.
pub(crate) fn resumption(run: &RunDir, overrides: &[String]) -> Result<Resumption> {
    let path = run.latest_checkpoint()?;
    let contents = checkpoint::read(&path)?;
    let trained = crate::run::trained_config(&path, &contents)?;
    let (cfg, _) = Config::load_for_resume(&run.config_path(), &trained, overrides)?;
    let (saved, taken) = Config::load_for_resume(&run.config_path(), &trained, &[])?;
    if let Some((field, ..)) = fixed_on_resume(&saved, &cfg) {
        bail!("{field} cannot change when resuming a run");
    }
    // A config.toml edited by hand would meet weights of another shape, or mislabel them.
    if let Some((field, trained_with, says)) = fixed_on_resume(&trained, &saved) {
        bail!(
            "{} says {field} = {says}, but {} was trained with {field} = {trained_with}; \
             put the run's setting back",
            run.config_path().display(),
            path.display(),
        );
    }
    let state: TrainState = serde_json::from_str(contents.meta("train_state")?)
        .with_context(|| format!("{}: unreadable training state", path.display()))?;
    // The run ends on an iteration count, which the checkpoint keeps.
    anyhow::ensure!(
        cfg.iterations() >= state.iteration,
        "total_steps = {} ends the run at iteration {}, before the {} it has trained \
         already; give at least {}",
        cfg.total_steps,
        cfg.iterations(),
        state.iteration,
        state.iteration * cfg.steps_per_iteration as u64
    );
    Ok(Resumption {
        changed: saved.differences(&cfg),
        cfg,
        taken,
        contents,
        state,
    })
}

/// Where an iteration's data comes from, and where new weights go.
pub trait SegmentSource: Send {
    /// Segments of equal length holding `samples` samples that the trainer may learn
    /// from at weights `version` (the source decides which versions it accepts); blocks until
    /// there are enough.
    fn next_batch(&mut self, version: u64, samples: usize) -> Result<Vec<Segment>>;
    /// Makes `weights` (version `version`) the behaviour policy from now on.
    fn publish(&mut self, version: u64, weights: &Contents) -> Result<()>;
    /// State a checkpoint keeps (random-number state), and its restoration on resume.
    fn save_state(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
    fn restore_state(&mut self, _state: &serde_json::Value) -> Result<()> {
        Ok(())
    }
}

/// The single-process source: one collector stepping `num_envs` environments here.
pub struct LocalCollector {
    collector: Collector,
    steps: usize,
}

impl LocalCollector {
    pub fn new(cfg: &Config, env_seed: u64) -> Result<LocalCollector> {
        Ok(LocalCollector {
            collector: Collector::new(cfg, env_seed, ptn_sample::action_noise_seed(cfg.seed))?,
            steps: cfg.horizon(),
        })
    }
}

impl SegmentSource for LocalCollector {
    fn next_batch(&mut self, _version: u64, _samples: usize) -> Result<Vec<Segment>> {
        Ok(vec![self.collector.collect(self.steps)?])
    }

    fn publish(&mut self, version: u64, weights: &Contents) -> Result<()> {
        self.collector.set_weights(version, weights)
    }

    fn save_state(&self) -> serde_json::Value {
        serde_json::to_value(&self.collector.rng).expect("rng serialises")
    }

    fn restore_state(&mut self, state: &serde_json::Value) -> Result<()> {
        // A run trained with actors keeps no collector state (the actors' is theirs): the
        // collector then goes on from its seed.
        if !state.is_null() {
            self.collector.rng =
                serde_json::from_value(state.clone()).context("collector random state")?;
        }
        Ok(())
    }
}

/// Counters and random state that a checkpoint carries besides the arrays.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainState {
    global_step: u64,
    iteration: u64,
    episodes: u64,
    adam_steps: u64,
    learner_rng: ChaCha8Rng,
    source_state: serde_json::Value,
    recent_returns: VecDeque<f64>,
    wall_seconds: f64,
}

pub struct Trainer {
    pub cfg: Config,
    run: RunDir,
    source: Box<dyn SegmentSource>,
    updater: Updater,
    global_step: u64,
    iteration: u64,
    episodes: u64,
    recent_returns: VecDeque<f64>,
    wall_seconds: f64,
}

impl Trainer {
    /// A fresh single-process run writing into `run`.
    pub fn new(cfg: Config, run: RunDir) -> Result<Trainer> {
        cfg.validate()?;
        let source = LocalCollector::new(&cfg, cfg.seed)?;
        Trainer::with_source(cfg, run, Box::new(source))
    }

    /// A fresh run learning from `source`.
    pub fn with_source(
        cfg: Config,
        run: RunDir,
        source: Box<dyn SegmentSource>,
    ) -> Result<Trainer> {
        cfg.validate()?;
        let mut trainer = Trainer::assemble(cfg, run.held()?, source)?;
        trainer.run.start(&trainer.cfg)?;
        let weights = trainer.updater.weights();
        trainer.source.publish(trainer.updater.version, &weights)?;
        Ok(trainer)
    }

    /// Continues the single-process run in `run` from its latest checkpoint. `overrides` may
    /// change settings that do not alter the network or the data layout (e.g. `total_steps`).
    pub fn resume(run: RunDir, overrides: &[String]) -> Result<Trainer> {
        Trainer::resume_with(run, overrides, |cfg, state_iteration| {
            // Episodes restart on resume; a seed apart from the run's first keeps them fresh.
            let env_seed = cfg
                .seed
                .wrapping_add(state_iteration.wrapping_mul(0x9e37_79b9));
            Ok(Box::new(LocalCollector::new(cfg, env_seed)?))
        })
    }

    /// Continues the run in `run` from its latest checkpoint, learning from the source that
    /// `source` makes for the resolved config and the checkpoint's iteration.
    pub fn resume_with(
        run: RunDir,
        overrides: &[String],
        source: impl FnOnce(&Config, u64) -> Result<Box<dyn SegmentSource>>,
    ) -> Result<Trainer> {
        let run = run.held()?;
        let Resumption {
            cfg,
            changed,
            taken,
            contents,
            state,
        } = resumption(&run, overrides)?;
        // A run with nothing left to train keeps its settings: saved, a change would only
        // show up, unannounced, in the next resume that trains.
        let finished = state.iteration == cfg.iterations();
        if !changed.is_empty() {
            let changes: Vec<String> = changed
                .iter()
                .map(|(key, was, now)| format!("{key} = {now} (was {was})"))
                .collect();
            if finished {
                ptn_process::note!(
                    "{} has trained all its {} steps: nothing trains, and {} is not saved; \
                     give a larger total_steps (--steps) to train on with it",
                    run.path().display(),
                    cfg.planned_steps(),
                    changes.join(", ")
                );
            } else {
                ptn_process::note!("resuming with {}", changes.join(", "));
            }
        }
        if !taken.is_empty() {
            ptn_process::note!(
                "{} lacks {}; the run continues with the checkpoint's",
                run.config_path().display(),
                taken.join(", ")
            );
        }

        let source = source(&cfg, state.iteration)?;
        let mut trainer = Trainer::assemble(cfg, run, source)?;
        trainer
            .updater
            .load(&contents, state.iteration, state.adam_steps)?;
        trainer.updater.rng = state.learner_rng;
        trainer.source.restore_state(&state.source_state)?;
        let weights = trainer.updater.weights();
        trainer.source.publish(trainer.updater.version, &weights)?;
        trainer.global_step = state.global_step;
        trainer.iteration = state.iteration;
        trainer.episodes = state.episodes;
        trainer.recent_returns = state.recent_returns;
        trainer.wall_seconds = state.wall_seconds;
        trainer
            .run
            .truncate_logs(&trainer.cfg, state.iteration, state.global_step)?;
        if !finished {
            trainer.run.save_config(&trainer.cfg)?;
        }
        Ok(trainer)
    }

    /// Source and updater for `cfg`, with counters at zero.
    fn assemble(cfg: Config, run: RunDir, source: Box<dyn SegmentSource>) -> Result<Trainer> {
        let task = cfg.env;
        let updater = Updater::new(&cfg, task.obs_dim(), task.act_dim());
        Ok(Trainer {
            cfg,
            run,
            source,
            updater,
            global_step: 0,
            iteration: 0,
            episodes: 0,
            recent_returns: VecDeque::new(),
            wall_seconds: 0.0,
        })
    }

    pub fn global_step(&self) -> u64 {
        self.global_step
    }

    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    pub fn act_dim(&self) -> usize {
        self.updater.act_dim()
    }

    /// The threads a minibatch step runs on now.
    pub fn update_threads(&self) -> usize {
        self.updater.update_threads()
    }

    pub fn run_dir(&self) -> &RunDir {
        &self.run
    }

    /// Trains to `total_steps`, calling `report` after every iteration; writes checkpoints,
    /// evaluations and the learning curve along the way and at the end.
    /// A stop request ([`ptn_model::stop`]) ends training at the next iteration boundary with a
    /// checkpoint of the last finished iteration (none where none finished since the start).
    pub fn train(&mut self, mut report: impl FnMut(&IterationReport)) -> Result<()> {
        let start = self.iteration;
        while self.iteration < self.cfg.iterations() {
            if ptn_model::stop::requested() {
                break;
            }
            let r = match self.iteration_step() {
                Err(err) if err.is::<ptn_model::stop::Stopped>() => break,
                r => r?,
            };
            self.run.log_iteration(&r)?;
            report(&r);
            let last = self.iteration == self.cfg.iterations();
            if self.cfg.eval_every > 0
                && (self.iteration.is_multiple_of(self.cfg.eval_every as u64) || last)
            {
                self.evaluate()?;
            }
            if self
                .iteration
                .is_multiple_of(self.cfg.checkpoint_every as u64)
                && !last
            {
                self.save_checkpoint()?;
            }
        }
        // A resumed run that trained nothing (finished already, or stopped at once) has its
        // latest checkpoint as it is; a new one stopped before its first iteration has
        // nothing to keep (its initial weights come from its seed), and weights version 0
        // is what the evaluators read as none.
        if self.iteration > start {
            self.save_checkpoint()?;
        }
        Ok(())
    }

    /// Runs the test policies on the current weights and logs them beside the training curve:
    /// the model-free mean, and for PTN/PPN the paper's tree policy.
    pub fn evaluate(&mut self) -> Result<Vec<Evaluation>> {
        let agent = Agent::from_contents(
            self.cfg.clone(),
            self.iteration,
            self.run.path().to_owned(),
            &self.updater.weights(),
        )?;
        let mut policies = vec![("mean", TestPolicy::Mean)];
        if agent.can_plan() {
            policies.push((
                "tree π-Q d=2 b=5",
                TestPolicy::Tree(TreeParams::paper(self.cfg.gamma)),
            ));
        }
        let never = AtomicBool::new(false);
        let seed = self.cfg.seed.wrapping_add(1_000_000 + self.iteration);
        let mut evaluations = Vec::new();
        for (name, policy) in policies {
            let episodes =
                agent.evaluate(self.cfg.eval_episodes, seed, &policy, &never, |_, _| {})?;
            let returns: Vec<f64> = episodes.iter().map(|e| e.total_reward).collect();
            let (mean, std) = mean_std(&returns);
            evaluations.push(Evaluation {
                policy: name,
                global_step: self.global_step,
                episodes: returns.len(),
                mean,
                std,
            });
        }
        self.run.log_evaluations(self.iteration, &evaluations)?;
        Ok(evaluations)
    }

    /// One iteration: collect → update → publish.
    pub fn iteration_step(&mut self) -> Result<IterationReport> {
        let started = Instant::now();
        // Collect. First: a source that gives up (a stop request) leaves the state as it was.
        let segments = self
            .source
            .next_batch(self.updater.version, self.cfg.steps_per_iteration)?;
        let collected = Instant::now();
        self.iteration += 1;
        let learning_rate = self.learning_rate();

        // Targets, then K epochs of minibatch steps.
        let update = self.updater.update(&segments, learning_rate)?;

        // Publish the next version.
        let weights = self.updater.weights();
        self.source.publish(self.updater.version, &weights)?;

        // Log.
        let start_step = self.global_step;
        let episodes = self.count_steps_and_episodes(&segments);
        let seconds = started.elapsed().as_secs_f64();
        self.wall_seconds += seconds;
        Ok(IterationReport {
            iteration: self.iteration,
            iterations: self.cfg.iterations(),
            global_step: self.global_step,
            total_steps: self.cfg.planned_steps(),
            wall_seconds: self.wall_seconds,
            sps: (self.global_step - start_step) as f64 / seconds,
            recent_return: (!self.recent_returns.is_empty()).then(|| {
                self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64
            }),
            episodes,
            learning_rate,
            loss: update.loss,
            explained_variance: update.explained_variance,
            grad_norm: update.grad_norm,
            reward_scale: update.reward_scale,
            collect_seconds: (collected - started).as_secs_f64(),
            targets_seconds: update.targets_seconds,
            update_seconds: update.update_seconds,
            gradient_steps: update.gradient_steps,
            skipped_steps: update.skipped_steps,
            thread_choice: update.thread_choice,
        })
    }

    /// This iteration's Adam step size: annealed linearly to 0 over the run, or constant.
    fn learning_rate(&self) -> f64 {
        if self.cfg.anneal_lr {
            let frac = 1.0 - (self.iteration - 1) as f64 / self.cfg.iterations() as f64;
            self.cfg.learning_rate * frac
        } else {
            self.cfg.learning_rate
        }
    }

    /// Advances the step and episode counters by what `segments` hold, and returns their
    /// finished episodes stamped with the global step they ended at (every segment's
    /// environments count), in order.
    fn count_steps_and_episodes(&mut self, segments: &[Segment]) -> Vec<(u64, Episode)> {
        let start_step = self.global_step;
        let num_envs: usize = segments.iter().map(|s| s.num_envs).sum();
        self.global_step += segments.iter().map(|s| s.samples() as u64).sum::<u64>();
        let mut episodes: Vec<(u64, Episode)> = segments
            .iter()
            .flat_map(|s| {
                s.episodes
                    .iter()
                    .map(|(t, e)| (start_step + ((t + 1) * num_envs) as u64, *e))
            })
            .collect();
        episodes.sort_by_key(|(step, _)| *step);
        for (_, episode) in &episodes {
            self.recent_returns.push_back(episode.total_reward);
            if self.recent_returns.len() > 100 {
                self.recent_returns.pop_front();
            }
        }
        self.episodes += episodes.len() as u64;
        episodes
    }

    /// Writes a checkpoint of everything needed to continue: weights, optimiser moments,
    /// normalisers, random state, counters.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        let state = TrainState {
            global_step: self.global_step,
            iteration: self.iteration,
            episodes: self.episodes,
            adam_steps: self.updater.adam.steps,
            learner_rng: self.updater.rng.clone(),
            source_state: self.source.save_state(),
            recent_returns: self.recent_returns.clone(),
            wall_seconds: self.wall_seconds,
        };
        let metadata = [
            ("train_state".to_owned(), serde_json::to_string(&state)?),
            ("config".to_owned(), self.cfg.to_toml()),
        ]
        .into();
        self.run.write_checkpoint(
            self.iteration,
            &Contents {
                arrays: self.updater.checkpoint_arrays(),
                metadata,
            },
        )?;
        // The figure only redraws what the logs hold: one that cannot be drawn is no reason
        // to stop training, and the next checkpoint tries again.
        if let Err(e) = self.run.plot_curve(&self.cfg) {
            tracing::warn!("curve.png was not redrawn: {e:#}");
        }
        Ok(())
    }
}
