//! The single-process trainer (Algorithm 2), in CleanRL's order: collect n steps with π_θ',
//! compute targets and θ' estimates, K epochs of shuffled minibatches, log, checkpoint.

use std::collections::VecDeque;
use std::time::Instant;

use anyhow::{Context, Result};
use ptn_tasks::{Assets, Episode, VecEnv};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use std::sync::atomic::AtomicBool;

use crate::adam::Adam;
use crate::agent::{Agent, TestPolicy, mean_std};
use crate::planner::TreeParams;
use crate::checkpoint::{self, Array, Contents};
use crate::config::{Algo, Config};
use crate::loss::{Batch, LossConfig, LossStats, Samples, ppo_loss, tree_loss};
use crate::model::Model;
use crate::normalize::{ObsNormalizer, RewardScaler};
use crate::run::RunDir;
use crate::targets::{Steps, gae, lookahead_masks};
use crate::weights;

/// Counters and random state that a checkpoint carries besides the arrays.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainState {
    global_step: u64,
    iteration: u64,
    episodes: u64,
    adam_steps: u64,
    rng: ChaCha8Rng,
    obs_count: f64,
    reward_scaler: RewardScaler,
    recent_returns: VecDeque<f64>,
    wall_seconds: f64,
}

/// One test policy's returns at one point of training.
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub policy: &'static str,
    pub global_step: u64,
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
}

/// What one iteration did, for logs and progress output.
#[derive(Clone, Debug)]
pub struct IterationReport {
    pub iteration: u64,
    pub iterations: u64,
    pub global_step: u64,
    pub total_steps: u64,
    pub wall_seconds: f64,
    /// Environment steps per second over this iteration (collection and update).
    pub sps: f64,
    pub episodes: Vec<(u64, Episode)>,
    /// Mean return of the last (up to) 100 finished episodes.
    pub recent_return: Option<f64>,
    pub learning_rate: f64,
    pub loss: LossStats,
    pub explained_variance: f64,
    pub grad_norm: f64,
    pub reward_scale: f64,
    /// Seconds spent collecting, computing targets, and in the K epochs of updates.
    pub collect_seconds: f64,
    pub targets_seconds: f64,
    pub update_seconds: f64,
    /// Gradient steps taken this iteration.
    pub gradient_steps: usize,
}

/// One iteration's collected data, step-major (`k = t·num_envs + e`).
struct Rollout {
    obs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    /// Normalised final observations of truncated steps: (sample, observation).
    truncated_obs: Vec<(usize, Vec<f32>)>,
    /// Normalised observations after the last step, one row per environment.
    last_obs: Vec<f32>,
    episodes: Vec<(u64, Episode)>,
}

pub struct Trainer {
    pub cfg: Config,
    run: RunDir,
    envs: VecEnv,
    vs: nn::VarStore,
    model: Model,
    adam: Adam,
    obs_norm: ObsNormalizer,
    reward_scaler: RewardScaler,
    rng: ChaCha8Rng,
    /// Normalised observations the policy acts on next.
    obs: Vec<f32>,
    global_step: u64,
    iteration: u64,
    episodes: u64,
    recent_returns: VecDeque<f64>,
    wall_seconds: f64,
}

impl Trainer {
    /// A fresh run writing into `run`.
    pub fn new(cfg: Config, run: RunDir) -> Result<Trainer> {
        cfg.validate()?;
        tch::manual_seed(cfg.seed as i64);
        let seed = cfg.seed;
        let mut trainer = Trainer::assemble(cfg, run, seed)?;
        trainer.run.start(&trainer.cfg)?;
        trainer.observe_reset();
        Ok(trainer)
    }

    /// Continues the run in `run` from its latest checkpoint. `overrides` may change settings
    /// that do not alter the network or the data layout (for example `total_steps`).
    pub fn resume(run: RunDir, overrides: &[String]) -> Result<Trainer> {
        let cfg = Config::load(Some(&run.config_path()), overrides)?;
        let saved = Config::load(Some(&run.config_path()), &[])?;
        for (field, same) in [
            ("env", cfg.env == saved.env),
            ("algo", cfg.algo == saved.algo),
            ("depth", cfg.depth == saved.depth),
            ("num_envs", cfg.num_envs == saved.num_envs),
            ("hidden_dim", cfg.hidden_dim == saved.hidden_dim),
            ("latent_dim", cfg.latent_dim == saved.latent_dim),
        ] {
            anyhow::ensure!(same, "{field} cannot change when resuming a run");
        }
        let path = run.latest_checkpoint()?;
        let contents = checkpoint::read(&path)?;
        let state: TrainState = serde_json::from_str(contents.meta("train_state")?)
            .with_context(|| format!("{}: unreadable training state", path.display()))?;

        // Episodes restart on resume; a seed apart from the run's first keeps them fresh.
        let env_seed = cfg.seed.wrapping_add(state.iteration.wrapping_mul(0x9e37_79b9));
        let mut trainer = Trainer::assemble(cfg, run, env_seed)?;
        weights::import(&trainer.vs, &mut trainer.obs_norm, &contents)?;
        let moments: Vec<(String, Tensor)> =
            contents.with_prefix("adam.").into_iter().map(|(n, a)| (n, a.to_tensor())).collect();
        trainer.adam.load_state(&moments, state.adam_steps)?;
        trainer.obs_norm.stats.count = state.obs_count;
        trainer.reward_scaler = state.reward_scaler;
        trainer.reward_scaler.returns.fill(0.0);
        trainer.rng = state.rng;
        trainer.global_step = state.global_step;
        trainer.iteration = state.iteration;
        trainer.episodes = state.episodes;
        trainer.recent_returns = state.recent_returns;
        trainer.wall_seconds = state.wall_seconds;
        trainer.run.truncate_logs(state.iteration, state.global_step)?;
        trainer.run.save_config(&trainer.cfg)?;
        trainer.observe_reset();
        Ok(trainer)
    }

    /// Environments, network, optimiser and normalisers for `cfg`, with counters at zero.
    fn assemble(cfg: Config, run: RunDir, env_seed: u64) -> Result<Trainer> {
        tch::set_num_threads(cfg.torch_threads as i32);
        let envs = VecEnv::new(cfg.env, cfg.num_envs, env_seed, &Assets::locate()?)?;
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Model::new(&vs.root(), cfg.algo, envs.obs_dim(), envs.act_dim(), cfg.hidden_dim, cfg.latent_dim);
        Ok(Trainer {
            adam: Adam::new(&vs, cfg.adam_epsilon),
            obs_norm: ObsNormalizer::new(envs.obs_dim(), cfg.obs_clip, cfg.normalize_observations),
            reward_scaler: RewardScaler::new(cfg.num_envs, cfg.gamma, cfg.reward_clip, cfg.scale_rewards),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x7e57_0000),
            cfg,
            run,
            envs,
            vs,
            model,
            obs: Vec::new(),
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

    pub fn run_dir(&self) -> &RunDir {
        &self.run
    }

    /// Trains to `total_steps`, calling `report` after every iteration; writes checkpoints
    /// and the learning curve along the way and at the end.
    pub fn train(&mut self, mut report: impl FnMut(&IterationReport)) -> Result<()> {
        while self.iteration < self.cfg.iterations() {
            let r = self.iteration_step()?;
            self.run.log_iteration(&r)?;
            report(&r);
            let last = self.iteration == self.cfg.iterations();
            if self.cfg.eval_every > 0 && (self.iteration.is_multiple_of(self.cfg.eval_every as u64) || last) {
                self.evaluate()?;
            }
            if self.iteration.is_multiple_of(self.cfg.checkpoint_every as u64) && !last {
                self.save_checkpoint()?;
            }
        }
        self.save_checkpoint()?;
        Ok(())
    }

    /// Runs the test policies on the current weights and logs them beside the training curve:
    /// the model-free mean, and for PTN/PPN the paper's tree policy.
    pub fn evaluate(&mut self) -> Result<Vec<Evaluation>> {
        let contents = Contents { arrays: self.weights(), metadata: Default::default() };
        let agent = Agent::from_contents(self.cfg.clone(), self.iteration, self.run.path().to_owned(), &contents)?;
        let mut policies = vec![("mean", TestPolicy::Mean)];
        if agent.can_plan() {
            policies.push(("tree π-Q d=2 b=5", TestPolicy::Tree(TreeParams::paper(self.cfg.gamma))));
        }
        let never = AtomicBool::new(false);
        let seed = self.cfg.seed.wrapping_add(1_000_000 + self.iteration);
        let mut evaluations = Vec::new();
        for (name, policy) in policies {
            let episodes = agent.evaluate(self.cfg.eval_episodes, seed, &policy, &never, |_, _| {})?;
            let returns: Vec<f64> = episodes.iter().map(|e| e.total_reward).collect();
            let (mean, std) = mean_std(&returns);
            evaluations.push(Evaluation { policy: name, global_step: self.global_step, episodes: returns.len(), mean, std });
        }
        self.run.log_evaluations(self.iteration, &evaluations)?;
        Ok(evaluations)
    }

    /// One iteration: rollout → targets → update.
    pub fn iteration_step(&mut self) -> Result<IterationReport> {
        let started = Instant::now();
        self.iteration += 1;
        let learning_rate = if self.cfg.anneal_lr {
            let frac = 1.0 - (self.iteration - 1) as f64 / self.cfg.iterations() as f64;
            self.cfg.learning_rate * frac
        } else {
            self.cfg.learning_rate
        };

        let rollout = self.collect()?;
        let collected = Instant::now();
        let (batch, explained_variance) = self.targets(&rollout);
        let targeted = Instant::now();
        let (loss, grad_norm, gradient_steps) = self.update(&batch, learning_rate);
        let updated = Instant::now();

        for (_, episode) in &rollout.episodes {
            self.recent_returns.push_back(episode.total_reward);
            if self.recent_returns.len() > 100 {
                self.recent_returns.pop_front();
            }
        }
        self.episodes += rollout.episodes.len() as u64;
        let seconds = started.elapsed().as_secs_f64();
        self.wall_seconds += seconds;
        Ok(IterationReport {
            iteration: self.iteration,
            iterations: self.cfg.iterations(),
            global_step: self.global_step,
            total_steps: self.cfg.iterations() * self.cfg.steps_per_iteration as u64,
            wall_seconds: self.wall_seconds,
            sps: self.cfg.steps_per_iteration as f64 / seconds,
            recent_return: (!self.recent_returns.is_empty())
                .then(|| self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64),
            episodes: rollout.episodes,
            learning_rate,
            loss,
            explained_variance,
            grad_norm,
            reward_scale: self.reward_scaler.std(),
            collect_seconds: (collected - started).as_secs_f64(),
            targets_seconds: (targeted - collected).as_secs_f64(),
            update_seconds: (updated - targeted).as_secs_f64(),
            gradient_steps,
        })
    }

    /// Normalises the environments' current observations (updating the running statistics).
    fn observe_reset(&mut self) {
        let raw = self.envs.obs();
        if self.obs_norm.enabled {
            self.obs_norm.stats.update_batch(raw, self.envs.num_envs());
        }
        self.obs = vec![0.0; raw.len()];
        self.obs_norm.normalize(raw, &mut self.obs);
    }

    /// Runs π_θ' for n steps: a ~ N(μ, σ), the task steps with `a` clipped to the action box,
    /// the learner keeps the unclipped `a` and its log-prob.
    fn collect(&mut self) -> Result<Rollout> {
        let (n_envs, obs_dim, act_dim) = (self.envs.num_envs(), self.envs.obs_dim(), self.envs.act_dim());
        let n = self.cfg.steps_per_iteration;
        let mut r = Rollout {
            obs: Vec::with_capacity(n * obs_dim),
            actions: Vec::with_capacity(n * act_dim),
            log_probs: Vec::with_capacity(n),
            rewards: vec![0.0; n],
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            truncated_obs: Vec::new(),
            last_obs: Vec::new(),
            episodes: Vec::new(),
        };
        let (low, high) = self.envs.action_bounds();
        let (low, high) = (low.to_vec(), high.to_vec());
        let log_std: Vec<f32> = Vec::try_from(self.model.log_std().detach()).expect("log-std converts");
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        let log_norm = -0.5 * (2.0 * std::f32::consts::PI).ln();
        let mut clipped = vec![0.0f64; n_envs * act_dim];
        let mut done = vec![false; n_envs];

        for t in 0..self.cfg.horizon() {
            let obs_t = Tensor::from_slice(&self.obs).view([n_envs as i64, obs_dim as i64]);
            let mean: Vec<f32> = tch::no_grad(|| Vec::try_from(self.model.policy_mean(&obs_t).view([-1])))
                .expect("policy mean converts");
            r.obs.extend_from_slice(&self.obs);
            for e in 0..n_envs {
                let mut log_prob = 0.0f32;
                for j in 0..act_dim {
                    let z: f32 = StandardNormal.sample(&mut self.rng);
                    let a = mean[e * act_dim + j] + std[j] * z;
                    log_prob += -0.5 * z * z - log_std[j] + log_norm;
                    r.actions.push(a);
                    clipped[e * act_dim + j] = (a as f64).clamp(low[j], high[j]);
                }
                r.log_probs.push(log_prob);
            }
            self.envs.step(&clipped)?;
            self.global_step += n_envs as u64;

            for ((d, te), tr) in done.iter_mut().zip(self.envs.terminated()).zip(self.envs.truncated()) {
                *d = *te || *tr;
            }
            self.reward_scaler.scale(self.envs.rewards(), &done, &mut r.rewards[t * n_envs..(t + 1) * n_envs]);
            r.terminated.extend_from_slice(self.envs.terminated());
            r.truncated.extend_from_slice(self.envs.truncated());
            for e in 0..n_envs {
                if self.envs.truncated()[e] && !self.envs.terminated()[e] {
                    let mut final_obs = vec![0.0f32; obs_dim];
                    self.obs_norm.normalize(self.envs.final_obs(e).expect("episode ended"), &mut final_obs);
                    r.truncated_obs.push((t * n_envs + e, final_obs));
                }
            }
            for episode in self.envs.take_episodes() {
                r.episodes.push((self.global_step, episode));
            }
            let raw = self.envs.obs();
            if self.obs_norm.enabled {
                self.obs_norm.stats.update_batch(raw, n_envs);
            }
            self.obs_norm.normalize(raw, &mut self.obs);
        }
        r.last_obs = self.obs.clone();
        Ok(r)
    }

    /// GAE targets, look-ahead indices and masks, and the θ' estimates (depth-0 values and
    /// rewards) the grounded clipping needs, all computed once for the iteration.
    fn targets(&self, r: &Rollout) -> (Batch, f64) {
        let n = r.log_probs.len();
        let n_envs = self.envs.num_envs();
        let (obs_dim, act_dim) = (self.envs.obs_dim() as i64, self.envs.act_dim() as i64);
        let obs = Tensor::from_slice(&r.obs).view([n as i64, obs_dim]);
        let actions = Tensor::from_slice(&r.actions).view([n as i64, act_dim]);

        let (values, old_rewards, last_values, truncated_values) = tch::no_grad(|| {
            let to_vec = |t: Tensor| Vec::<f32>::try_from(t.contiguous().view([-1])).expect("converts");
            let values = self.model.value(&obs);
            let old_rewards = match &self.model {
                Model::Tree(net) => net.reward(&net.encode(&obs), &actions),
                Model::Ppo(_) => Tensor::zeros([n as i64], (Kind::Float, Device::Cpu)),
            };
            let last = self.model.value(&Tensor::from_slice(&r.last_obs).view([n_envs as i64, obs_dim]));
            let truncated: Vec<f32> = if r.truncated_obs.is_empty() {
                Vec::new()
            } else {
                let rows: Vec<f32> = r.truncated_obs.iter().flat_map(|(_, o)| o.iter().copied()).collect();
                to_vec(self.model.value(&Tensor::from_slice(&rows).view([-1, obs_dim])))
            };
            (values, old_rewards, to_vec(last), truncated)
        });
        let value_list: Vec<f32> = Vec::try_from(&values).expect("values convert");

        // The value of the state each step led to (see `targets::gae`).
        let mut next_values: Vec<f32> =
            (0..n).map(|k| if k + n_envs < n { value_list[k + n_envs] } else { last_values[k % n_envs] }).collect();
        for ((k, _), v) in r.truncated_obs.iter().zip(&truncated_values) {
            next_values[*k] = *v;
        }
        let (gamma, lambda) = (self.cfg.gamma as f32, self.cfg.gae_lambda as f32);
        let steps = Steps {
            rewards: &r.rewards,
            values: &value_list,
            next_values: &next_values,
            terminated: &r.terminated,
            truncated: &r.truncated,
            num_envs: n_envs,
        };
        let (mut advantages, returns) = gae(&steps, gamma, lambda);

        let explained_variance = explained_variance(&value_list, &returns);
        if self.cfg.normalize_advantages {
            let mean = advantages.iter().sum::<f32>() / n as f32;
            let var = advantages.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / n as f32;
            let std = var.sqrt() + 1e-8;
            for a in &mut advantages {
                *a = (*a - mean) / std;
            }
        }
        let depth = if self.cfg.algo == Algo::Ppo { 0 } else { self.cfg.depth };
        let masks = lookahead_masks(&r.terminated, &r.truncated, n_envs, depth);
        let old_values: Vec<f32> = value_list;
        let old_rewards: Vec<f32> = Vec::try_from(&old_rewards).expect("rewards convert");
        let batch = Batch::new(Samples {
            obs,
            actions: &r.actions,
            advantages: &advantages,
            returns: &returns,
            rewards: &r.rewards,
            old_log_probs: &r.log_probs,
            old_values: &old_values,
            old_rewards: &old_rewards,
            masks: &masks,
            num_envs: n_envs,
        });
        (batch, explained_variance)
    }

    /// K epochs of shuffled minibatches of M samples; returns the loss statistics and gradient
    /// norm (before clipping) averaged over the last epoch, and the number of gradient steps.
    fn update(&mut self, batch: &Batch, learning_rate: f64) -> (LossStats, f64, usize) {
        let n = batch.obs.size()[0] as usize;
        let cfg = LossConfig {
            algo: self.cfg.algo,
            depth: self.cfg.depth,
            clip_epsilon: self.cfg.clip_epsilon,
            value_coef: self.cfg.value_coef,
            reward_coef: self.cfg.reward_coef,
            entropy_coef: self.cfg.entropy_coef,
        };
        let mut order: Vec<i64> = (0..n as i64).collect();
        let mut mean = StatsMean::default();
        let mut gradient_steps = 0;
        for epoch in 0..self.cfg.epochs {
            order.shuffle(&mut self.rng);
            for chunk in order.chunks(self.cfg.minibatch_size) {
                let rows = Tensor::from_slice(chunk);
                let loss = match &self.model {
                    Model::Tree(net) => tree_loss(net, batch, &rows, &cfg),
                    Model::Ppo(net) => ppo_loss(net, batch, &rows, &cfg),
                };
                self.adam.zero_grad();
                loss.total.backward();
                let norm = self.adam.step(learning_rate, self.cfg.max_grad_norm);
                gradient_steps += 1;
                // Statistics of the last epoch only: they are a diagnostic, and not free.
                if epoch + 1 == self.cfg.epochs {
                    mean.add(&loss.stats(), norm);
                }
            }
        }
        let (stats, grad_norm) = mean.finish();
        (stats, grad_norm, gradient_steps)
    }

    /// The network and observation normaliser as arrays: what actors and evaluators load.
    pub fn weights(&self) -> Vec<(String, Array)> {
        weights::export(&self.vs, &self.obs_norm)
    }

    /// Writes a checkpoint of everything needed to continue: weights, optimiser moments,
    /// normalisers, random state, counters.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        let mut arrays = self.weights();
        arrays.extend(self.adam.state().into_iter().map(|(name, t)| (format!("adam.{name}"), Array::from_tensor(&t))));
        let state = TrainState {
            global_step: self.global_step,
            iteration: self.iteration,
            episodes: self.episodes,
            adam_steps: self.adam.steps,
            rng: self.rng.clone(),
            obs_count: self.obs_norm.stats.count,
            reward_scaler: self.reward_scaler.clone(),
            recent_returns: self.recent_returns.clone(),
            wall_seconds: self.wall_seconds,
        };
        let metadata = [
            ("train_state".to_owned(), serde_json::to_string(&state)?),
            ("config".to_owned(), self.cfg.to_toml()),
        ]
        .into();
        self.run.write_checkpoint(self.iteration, &Contents { arrays, metadata })?;
        self.run.plot_curve(&self.cfg)?;
        Ok(())
    }
}

/// `1 − Var(R − V) / Var(R)`.
fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let var = |xs: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = xs.collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64
    };
    let var_r = var(&mut returns.iter().map(|&r| r as f64));
    if var_r == 0.0 {
        return f64::NAN;
    }
    1.0 - var(&mut returns.iter().zip(values).map(|(r, v)| (r - v) as f64)) / var_r
}

/// Running mean of per-minibatch loss statistics.
#[derive(Default)]
struct StatsMean {
    sum: LossStats,
    grad_norm: f64,
    count: usize,
}

impl StatsMean {
    fn add(&mut self, s: &LossStats, grad_norm: f64) {
        let add_all = |acc: &mut Vec<f64>, xs: &[f64]| {
            acc.resize(xs.len().max(acc.len()), 0.0);
            for (a, x) in acc.iter_mut().zip(xs) {
                *a += x;
            }
        };
        self.sum.total += s.total;
        add_all(&mut self.sum.policy, &s.policy);
        add_all(&mut self.sum.value, &s.value);
        add_all(&mut self.sum.reward, &s.reward);
        self.sum.entropy += s.entropy;
        self.sum.approx_kl += s.approx_kl;
        self.sum.clip_fraction += s.clip_fraction;
        self.grad_norm += grad_norm;
        self.count += 1;
    }

    fn finish(self) -> (LossStats, f64) {
        let c = self.count.max(1) as f64;
        let scale = |xs: Vec<f64>| xs.into_iter().map(|x| x / c).collect();
        (
            LossStats {
                total: self.sum.total / c,
                policy: scale(self.sum.policy),
                value: scale(self.sum.value),
                reward: scale(self.sum.reward),
                entropy: self.sum.entropy / c,
                approx_kl: self.sum.approx_kl / c,
                clip_fraction: self.sum.clip_fraction / c,
            },
            self.grad_norm / c,
        )
    }
}
