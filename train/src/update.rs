//! The update step of Algorithm 2 (the learner side): from the segments of one iteration, the targets and θ'
//! estimates, K epochs of shuffled minibatches of the PTN/PPN/PPO loss, and the next weights
//! version, published with the normaliser statistics folded in from the segments.

use std::time::Instant;

use anyhow::{Result, ensure};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor, nn};

use crate::adam::Adam;
use crate::backprop::Objective;
use crate::loss::{Batch, LossConfig, Samples};
use crate::report::{LossStats, UpdateReport};
use crate::targets::{Steps, gae, lookahead_masks};
use ptn_model::checkpoint::{Array, Contents};
use ptn_model::config::{Algo, Config, WeightInit};
use ptn_model::networks::Model;
use ptn_model::weights;
use ptn_segment::normalize::{RewardScaler, RunningMeanStd};
use ptn_segment::{Joined, Segment, join};

pub struct Updater {
    pub cfg: Config,
    vs: nn::VarStore,
    model: Model,
    pub adam: Adam,
    /// The loss and its gradient on a minibatch.
    objective: Objective,
    pub obs_stats: RunningMeanStd,
    pub return_stats: RunningMeanStd,
    /// Minibatch shuffles.
    pub rng: ChaCha8Rng,
    /// Version of the current weights; each update publishes the next.
    pub version: u64,
    obs_dim: usize,
    act_dim: usize,
}

impl Updater {
    /// A fresh network for `cfg` (libtorch's generator seeded with `cfg.seed`), version 0.
    pub fn new(cfg: &Config, obs_dim: usize, act_dim: usize) -> Updater {
        tch::set_num_threads(cfg.torch_threads as i32);
        tch::manual_seed(cfg.seed as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Model::new(
            &vs.root(),
            cfg.algo,
            obs_dim,
            act_dim,
            cfg.hidden_dim,
            cfg.latent_dim,
        );
        if cfg.weight_init == WeightInit::Pytorch {
            pytorch_weights(&vs);
        }
        scale_policy_output(&vs, cfg.policy_init_scale);
        let adam = Adam::new(&vs, cfg.adam_epsilon);
        let objective = Objective::new(&vs, &adam, LossConfig::of(cfg), cfg.minibatch_threads())
            .expect("the network has the layers its objective reads");
        Updater {
            adam,
            objective,
            obs_stats: RunningMeanStd::new(obs_dim),
            return_stats: RunningMeanStd::new(1),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x7e57_0000),
            cfg: cfg.clone(),
            vs,
            model,
            version: 0,
            obs_dim,
            act_dim,
        }
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The threads a minibatch step runs on now (see [`Objective::threads`]).
    pub fn update_threads(&self) -> usize {
        self.objective.threads()
    }

    /// The current weights: network, observation statistics, return statistics.
    pub fn weights(&self) -> Contents {
        Contents {
            arrays: weights::export(&self.vs, &self.obs_stats, &self.return_stats),
            // Subscribers that never registered (evaluators) learn the run's settings here.
            metadata: [("config".to_owned(), self.cfg.to_toml())].into(),
        }
    }

    /// Restores weights (and, when present, optimiser moments) saved from a learner.
    pub fn load(&mut self, contents: &Contents, version: u64, adam_steps: u64) -> Result<()> {
        let mut obs_norm =
            ptn_segment::normalize::ObsNormalizer::new(self.obs_dim, self.cfg.obs_clip, true);
        weights::import(&self.vs, &mut obs_norm, contents)?;
        self.obs_stats = obs_norm.stats;
        self.return_stats = weights::stats(contents, "return_norm", 1)?;
        let moments: Vec<(String, Tensor)> = contents
            .with_prefix("adam.")
            .into_iter()
            .map(|(n, a)| (n, a.to_tensor()))
            .collect();
        self.adam.load_state(&moments, adam_steps)?;
        self.objective.weights_moved();
        self.version = version;
        Ok(())
    }

    /// Weights plus optimiser moments, for checkpoints.
    pub fn checkpoint_arrays(&self) -> Vec<(String, Array)> {
        let mut arrays = self.weights().arrays;
        arrays.extend(
            self.adam
                .state()
                .into_iter()
                .map(|(name, t)| (format!("adam.{name}"), Array::from_tensor(&t))),
        );
        arrays
    }

    /// One iteration's update from `segments` (equal length and widths): targets, K epochs,
    /// then the normaliser statistics of the segments are folded in and the version advances.
    pub fn update(&mut self, segments: &[Segment], learning_rate: f64) -> Result<UpdateReport> {
        ensure!(!segments.is_empty(), "an update needs at least one segment");
        let first = &segments[0];
        ensure!(
            segments.iter().all(|s| s.steps == first.steps
                && s.obs_dim == self.obs_dim
                && s.act_dim == self.act_dim),
            "segments of one update must have equal length and the task's widths"
        );
        let started = Instant::now();
        let joined = join(segments);
        let (batch, explained_variance) = self.targets(&joined);
        let targeted = Instant::now();
        let (loss, grad_norm, gradient_steps, skipped_steps) = self.optimise(&batch, learning_rate);
        for s in segments {
            self.obs_stats.merge(&s.obs_stats);
            self.return_stats.merge(&s.return_stats);
        }
        self.version += 1;
        Ok(UpdateReport {
            loss,
            grad_norm,
            explained_variance,
            gradient_steps,
            skipped_steps,
            targets_seconds: (targeted - started).as_secs_f64(),
            update_seconds: targeted.elapsed().as_secs_f64(),
            reward_scale: if self.cfg.scale_rewards {
                RewardScaler::std_of(&self.return_stats)
            } else {
                1.0
            },
            thread_choice: self.objective.take_choice(),
        })
    }

    /// GAE targets, look-ahead indices and masks, and the θ' estimates (depth-0 values and
    /// rewards) the grounded clipping needs, all computed once for the iteration.
    fn targets(&self, r: &Joined) -> (Batch, f64) {
        let n = r.log_probs.len();
        let obs = Tensor::from_slice(&r.obs).view([n as i64, self.obs_dim as i64]);
        let estimates = self.estimates(r, &obs);
        let next_values = next_values(r, &estimates);
        let steps = Steps {
            rewards: &r.rewards,
            values: &estimates.values,
            next_values: &next_values,
            terminated: &r.terminated,
            truncated: &r.truncated,
            num_envs: r.num_envs,
        };
        let (gamma, lambda) = (self.cfg.gamma as f32, self.cfg.gae_lambda as f32);
        let (mut advantages, returns) = gae(&steps, gamma, lambda);
        let explained_variance = explained_variance(&estimates.values, &returns);
        if self.cfg.normalize_advantages {
            standardise(&mut advantages);
        }
        let depth = if self.cfg.algo == Algo::Ppo {
            0
        } else {
            self.cfg.depth
        };
        let masks = lookahead_masks(&r.terminated, &r.truncated, r.num_envs, depth);
        let batch = Batch::new(Samples {
            obs,
            actions: &r.actions,
            advantages: &advantages,
            returns: &returns,
            rewards: &r.rewards,
            old_log_probs: &r.log_probs,
            old_values: &estimates.values,
            old_rewards: &estimates.rewards,
            masks: &masks,
            num_envs: r.num_envs,
        });
        (batch, explained_variance)
    }

    /// The current (θ') network's values of every step, of each environment's last state and
    /// of the truncated steps' final states, and its rewards of every step (zero for PPO).
    fn estimates(&self, r: &Joined, obs: &Tensor) -> Estimates {
        let n = r.log_probs.len() as i64;
        let obs_dim = self.obs_dim as i64;
        let to_vec = |t: Tensor| Vec::<f32>::try_from(t.contiguous().view([-1])).expect("converts");
        tch::no_grad(|| {
            let rewards = match &self.model {
                Model::Tree(net) => {
                    let actions = Tensor::from_slice(&r.actions).view([n, self.act_dim as i64]);
                    net.reward(&net.encode(obs), &actions)
                }
                Model::Ppo(_) => Tensor::zeros([n], (Kind::Float, Device::Cpu)),
            };
            let last_obs = Tensor::from_slice(&r.last_obs).view([r.num_envs as i64, obs_dim]);
            let truncated = if r.truncated_obs.is_empty() {
                Vec::new()
            } else {
                let rows: Vec<f32> = r
                    .truncated_obs
                    .iter()
                    .flat_map(|(_, o)| o.iter().copied())
                    .collect();
                to_vec(
                    self.model
                        .value(&Tensor::from_slice(&rows).view([-1, obs_dim])),
                )
            };
            Estimates {
                values: to_vec(self.model.value(obs)),
                rewards: to_vec(rewards),
                last_values: to_vec(self.model.value(&last_obs)),
                truncated_values: truncated,
            }
        })
    }

    /// K epochs of shuffled minibatches of M samples; returns the loss statistics and gradient
    /// norm (before clipping) averaged over the last epoch, and the number of gradient steps.
    fn optimise(&mut self, batch: &Batch, learning_rate: f64) -> (LossStats, f64, usize, usize) {
        let n = batch.obs.size()[0] as usize;
        let mut order: Vec<i64> = (0..n as i64).collect();
        let mut mean = StatsMean::default();
        let (mut gradient_steps, mut skipped) = (0, 0);
        // Each step leaves the gradient buffer zeroed for the next.
        self.adam.zero_grad();
        for epoch in 0..self.cfg.epochs {
            order.shuffle(&mut self.rng);
            for rows in order.chunks(self.cfg.minibatch_size) {
                let stats = self.objective.minibatch(batch, rows);
                let norm =
                    self.objective
                        .apply(&mut self.adam, learning_rate, self.cfg.max_grad_norm);
                gradient_steps += 1;
                if !norm.is_finite() {
                    skipped += 1;
                    continue;
                }
                // Statistics of the last epoch only, as a diagnostic of where the update ended.
                if epoch + 1 == self.cfg.epochs {
                    mean.add(&stats, norm);
                }
            }
        }
        let (stats, grad_norm) = mean.finish();
        (stats, grad_norm, gradient_steps, skipped)
    }
}

/// Draws every linear layer's weight `[out, in]` again as PyTorch's `nn.Linear` does:
/// uniform within ±1/√in, from libtorch's seeded generator in the order of the layers' names
/// (the variables come in a map's order, which differs from process to process), so a seed
/// still decides every weight.
fn pytorch_weights(vs: &nn::VarStore) {
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| {
        for (name, v) in variables {
            if name.ends_with(".weight") && v.dim() == 2 {
                let bound = 1.0 / (v.size()[1] as f64).sqrt();
                let _ = v.shallow_clone().uniform_(-bound, bound);
            }
        }
    });
}

/// Multiplies the model-free policy's output layer (PPO's `actor.out`, PTN/PPN's
/// `policy.out`) by `scale`, for `policy_init_scale`.
fn scale_policy_output(vs: &nn::VarStore, scale: f64) {
    if scale == 1.0 {
        return;
    }
    let variables = vs.variables();
    tch::no_grad(|| {
        for prefix in ["actor.out", "policy.out"] {
            for part in ["weight", "bias"] {
                if let Some(v) = variables.get(&format!("{prefix}.{part}")) {
                    let _ = v.shallow_clone().g_mul_scalar_(scale);
                }
            }
        }
    });
}

/// What the network being updated (θ') says of an iteration's steps, before the update.
struct Estimates {
    values: Vec<f32>,
    rewards: Vec<f32>,
    last_values: Vec<f32>,
    truncated_values: Vec<f32>,
}

/// The value of the state each step led to (see `targets::gae`): the next step's of the same
/// environment, the last state's after the segment's end, or the truncated step's final state.
fn next_values(r: &Joined, estimates: &Estimates) -> Vec<f32> {
    let (n, n_envs) = (estimates.values.len(), r.num_envs);
    let mut next: Vec<f32> = (0..n)
        .map(|k| {
            if k + n_envs < n {
                estimates.values[k + n_envs]
            } else {
                estimates.last_values[k % n_envs]
            }
        })
        .collect();
    for ((k, _), v) in r.truncated_obs.iter().zip(&estimates.truncated_values) {
        next[*k] = *v;
    }
    next
}

/// Shifts and scales to mean 0 and std 1 (the std offset by 1e-8), as PPO2 does advantages.
fn standardise(xs: &mut [f32]) {
    let n = xs.len() as f32;
    let mean = xs.iter().sum::<f32>() / n;
    let var = xs.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / n;
    let std = var.sqrt() + 1e-8;
    for a in xs {
        *a = (*a - mean) / std;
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
        self.sum.add(s);
        self.grad_norm += grad_norm;
        self.count += 1;
    }

    /// The means; NaN where no step was averaged (every one of them skipped).
    fn finish(self) -> (LossStats, f64) {
        let c = match self.count {
            0 => f64::NAN,
            n => n as f64,
        };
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh network of `algo` and a copy of its variables as they started.
    fn network(algo: Algo) -> (nn::VarStore, Vec<(String, Tensor)>) {
        let vs = nn::VarStore::new(Device::Cpu);
        let _model = Model::new(&vs.root(), algo, 11, 3, 128, 128);
        let before = vs
            .variables()
            .into_iter()
            .map(|(name, v)| (name, v.copy()))
            .collect();
        (vs, before)
    }

    #[test]
    fn samples_that_overflow_the_loss_leave_the_network_as_it_was() {
        // Behaviour log-probabilities of −3e38 are finite, so the wire lets them through, but
        // every probability ratio overflows: each step's gradient is not finite and is
        // skipped, and the next version's network is the last one's.
        for algo in ["ppo", "ptn"] {
            let set = [
                format!("algo={algo}"),
                "steps_per_iteration=64".to_owned(),
                "minibatch_size=32".to_owned(),
                "epochs=2".to_owned(),
            ];
            let cfg = Config::load(None, &set).unwrap();
            let (obs_dim, n) = (3, 64);
            let segment = Segment {
                weights_version: 0,
                num_envs: 1,
                steps: n,
                obs_dim,
                act_dim: 1,
                obs: vec![0.5; n * obs_dim].into(),
                actions: vec![0.0; n].into(),
                log_probs: vec![-3e38; n].into(),
                rewards: (0..n).map(|k| (k % 5) as f32).collect::<Vec<_>>().into(),
                terminated: vec![false; n],
                truncated: vec![false; n],
                truncated_obs: vec![],
                last_obs: vec![0.5; obs_dim].into(),
                obs_stats: RunningMeanStd::new(obs_dim),
                return_stats: RunningMeanStd::new(1),
                episodes: vec![],
            };
            let mut updater = Updater::new(&cfg, obs_dim, 1);
            let network = |u: &Updater| -> Vec<(String, Array)> {
                let mut arrays: Vec<_> = u
                    .weights()
                    .arrays
                    .into_iter()
                    .filter(|(name, _)| name.starts_with("model."))
                    .collect();
                arrays.sort_by(|a, b| a.0.cmp(&b.0));
                arrays
            };
            let before = network(&updater);
            let report = updater.update(&[segment], 3e-4).unwrap();
            assert_eq!(report.gradient_steps, 4, "{algo}");
            assert_eq!(report.skipped_steps, 4, "{algo}");
            assert_eq!(
                network(&updater),
                before,
                "{algo}: the network did not move"
            );
            assert!(!before.is_empty());
        }
    }

    #[test]
    fn policy_init_scale_scales_only_the_policy_output_layer() {
        for (algo, out) in [(Algo::Ppo, "actor.out"), (Algo::Ptn, "policy.out")] {
            let (vs, before) = network(algo);
            scale_policy_output(&vs, 0.01);
            let after = vs.variables();
            for (name, v) in &before {
                let factor = if name.starts_with(out) { 0.01 } else { 1.0 };
                assert!(
                    after[name].allclose(&(v * factor), 1e-6, 1e-9, false),
                    "{algo} {name}"
                );
            }
            assert!(after.contains_key(&format!("{out}.weight")), "{algo}");
        }
    }

    #[test]
    fn pytorch_init_draws_weights_within_pytorchs_bound_and_keeps_biases() {
        for algo in [Algo::Ppo, Algo::Ptn] {
            let (vs, before) = network(algo);
            pytorch_weights(&vs);
            let after = vs.variables();
            let mut weights = 0;
            for (name, v) in &before {
                let max = |t: &Tensor| f64::try_from(t.abs().max()).unwrap();
                if name.ends_with(".weight") {
                    weights += 1;
                    let fan_in = v.size()[1] as f64;
                    let drawn = max(&after[name]);
                    assert!(
                        drawn <= 1.0 / fan_in.sqrt() + 1e-7,
                        "{algo} {name}: {drawn}"
                    );
                    // tch's bound is √6 times wider, and its draws reach past PyTorch's.
                    assert!(max(v) > 1.5 / fan_in.sqrt(), "{algo} {name}: {}", max(v));
                } else {
                    assert!(after[name].equal(v), "{algo} {name} is kept");
                }
            }
            assert!(weights >= 4, "{algo}: {weights} weights");
        }
    }
}
