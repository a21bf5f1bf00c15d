//! The sampler side of Algorithm 2: N environments stepped with the behaviour policy π_θ' of
//! the latest weights, batched inference, and [`Segment`]s of T steps for the learner.
//!
//! Observations are normalised and rewards scaled with the statistics published with the
//! weights; the statistics of what was seen travel back in the segment, and the learner folds
//! them in for the next version. So every collector of one version normalises alike, however
//! many there are, and one collector reproduces the single-process trainer exactly. With
//! `stats_update = "step"` a collector also folds in each step as it goes (`VecNormalize`'s
//! schedule) from the published statistics, and the learner's fold of the segment lands where
//! a lone collector's did.

use anyhow::Result;
use ptn_tasks::{Assets, VecEnv};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tch::{Device, nn};

use ptn_model::checkpoint::Contents;
use ptn_model::config::{Config, StatsUpdate};
use ptn_model::networks::Model;
use ptn_model::policy_mean::{Activations, PolicyMean};
use ptn_model::weights;
use ptn_segment::Segment;
use ptn_segment::normalize::{ObsNormalizer, RewardScaler, RunningMeanStd};

pub struct Collector {
    envs: VecEnv,
    vs: nn::VarStore,
    model: Model,
    algo: ptn_model::config::Algo,
    /// The policy's mean of the weights adopted last, computed without libtorch.
    policy: PolicyMean,
    activations: Activations,
    obs_norm: ObsNormalizer,
    /// Fold each step's observations into `obs_norm` before normalising them.
    obs_stats_per_step: bool,
    reward_scaler: RewardScaler,
    pub rng: ChaCha8Rng,
    version: u64,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
}

/// The seed of the action noise of a run or actor seeded `seed`: a stream apart from the
/// environments', which are seeded from `seed` itself.
pub fn action_noise_seed(seed: u64) -> u64 {
    seed ^ 0xac70_0000
}

/// Refuses more environments than one collector steps, naming the way to spread them.
pub fn check_envs(num_envs: usize) -> Result<()> {
    anyhow::ensure!(
        num_envs <= ptn_segment::MAX_COLLECTOR_ENVS,
        "num_envs ({num_envs}) is more than one process steps (at most {}); spread them over \
         actors with --actors",
        ptn_segment::MAX_COLLECTOR_ENVS
    );
    Ok(())
}

impl Collector {
    /// `cfg.num_envs` environments seeded from `env_seed`; action noise from `rng_seed`.
    /// Call [`Collector::set_weights`] before collecting.
    pub fn new(cfg: &Config, env_seed: u64, rng_seed: u64) -> Result<Collector> {
        check_envs(cfg.num_envs)?;
        // The same intra-op threads as the learner: matrix products then round alike, so an
        // actor process acts exactly as the single-process trainer's collector would.
        tch::set_num_threads(cfg.torch_threads as i32);
        let envs = VecEnv::new(cfg.env, cfg.num_envs, env_seed, &Assets::locate()?)?;
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Model::new(
            &vs.root(),
            cfg.algo,
            envs.obs_dim(),
            envs.act_dim(),
            cfg.hidden_dim,
            cfg.latent_dim,
        );
        let (low, high) = envs.action_bounds();
        let (action_low, action_high) = (low.to_vec(), high.to_vec());
        let policy = PolicyMean::from_vars(&vs, cfg.algo)?;
        let per_step = cfg.stats_update == StatsUpdate::Step;
        Ok(Collector {
            obs_norm: ObsNormalizer::new(envs.obs_dim(), cfg.obs_clip, cfg.normalize_observations),
            obs_stats_per_step: per_step,
            reward_scaler: RewardScaler::new(
                cfg.num_envs,
                cfg.gamma,
                cfg.reward_clip,
                cfg.scale_rewards,
                per_step,
            ),
            envs,
            vs,
            model,
            algo: cfg.algo,
            policy,
            activations: Activations::default(),
            rng: ChaCha8Rng::seed_from_u64(rng_seed),
            version: 0,
            action_low,
            action_high,
        })
    }

    /// Adopts published weights: the network, the observation statistics, the reward scale.
    pub fn set_weights(&mut self, version: u64, contents: &Contents) -> Result<()> {
        weights::import(&self.vs, &mut self.obs_norm, contents)?;
        self.policy = PolicyMean::from_vars(&self.vs, self.algo)?;
        self.reward_scaler.stats = weights::stats(contents, "return_norm", 1)?;
        self.version = version;
        Ok(())
    }

    /// Runs π_θ' for `steps` steps of every environment: a ~ N(μ, σ), the task steps with `a`
    /// clipped to the action box, the segment keeps the unclipped `a` and its log-prob.
    pub fn collect(&mut self, steps: usize) -> Result<Segment> {
        let (n_envs, obs_dim, act_dim) = (
            self.envs.num_envs(),
            self.envs.obs_dim(),
            self.envs.act_dim(),
        );
        let n = steps * n_envs;
        let mut obs = vec![0.0; n * obs_dim];
        let mut actions = Vec::with_capacity(n * act_dim);
        let mut log_probs = Vec::with_capacity(n);
        let mut rewards = vec![0.0; n];
        let mut terminated = Vec::with_capacity(n);
        let mut truncated = Vec::with_capacity(n);
        let mut truncated_obs = Vec::new();
        let mut episodes = Vec::new();
        let mut raw_seen = Vec::with_capacity(n * obs_dim);
        let log_std: Vec<f32> =
            Vec::try_from(self.model.log_std().detach()).expect("log-std converts");
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        let log_norm = -0.5 * (2.0 * std::f32::consts::PI).ln();
        let mut clipped = vec![0.0f64; n_envs * act_dim];
        let mut done = vec![false; n_envs];

        for t in 0..steps {
            let rows = t * n_envs..(t + 1) * n_envs;
            raw_seen.extend_from_slice(self.envs.obs());
            if self.obs_stats_per_step {
                self.obs_norm.stats.update_batch(self.envs.obs(), n_envs);
            }
            let obs_t = &mut obs[rows.start * obs_dim..rows.end * obs_dim];
            self.obs_norm.normalize(self.envs.obs(), obs_t);
            let mean = self.policy.forward(obs_t, n_envs, &mut self.activations);
            for e in 0..n_envs {
                let mut log_prob = 0.0f32;
                for j in 0..act_dim {
                    let z: f32 = StandardNormal.sample(&mut self.rng);
                    let a = mean[e * act_dim + j] + std[j] * z;
                    log_prob += -0.5 * z * z - log_std[j] + log_norm;
                    actions.push(a);
                    clipped[e * act_dim + j] =
                        (a as f64).clamp(self.action_low[j], self.action_high[j]);
                }
                log_probs.push(log_prob);
            }
            self.envs.step(&clipped)?;

            for ((d, te), tr) in done
                .iter_mut()
                .zip(self.envs.terminated())
                .zip(self.envs.truncated())
            {
                *d = *te || *tr;
            }
            self.reward_scaler
                .scale(self.envs.rewards(), &done, &mut rewards[rows.clone()]);
            terminated.extend_from_slice(self.envs.terminated());
            truncated.extend_from_slice(self.envs.truncated());
            for e in 0..n_envs {
                if self.envs.truncated()[e] && !self.envs.terminated()[e] {
                    let mut final_obs = vec![0.0f32; obs_dim];
                    self.obs_norm.normalize(
                        self.envs.final_obs(e).expect("episode ended"),
                        &mut final_obs,
                    );
                    truncated_obs.push((rows.start + e, final_obs));
                }
            }
            episodes.extend(
                self.envs
                    .take_episodes()
                    .into_iter()
                    .map(|episode| (t, episode)),
            );
        }
        let mut last_obs = vec![0.0; n_envs * obs_dim];
        self.obs_norm.normalize(self.envs.obs(), &mut last_obs);
        Ok(Segment {
            weights_version: self.version,
            num_envs: n_envs,
            steps,
            obs_dim,
            act_dim,
            obs: obs.into(),
            actions: actions.into(),
            log_probs: log_probs.into(),
            rewards: rewards.into(),
            terminated,
            truncated,
            truncated_obs,
            last_obs: last_obs.into(),
            obs_stats: RunningMeanStd::of_batch(&raw_seen, n),
            return_stats: self.reward_scaler.take_returns(),
            episodes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    /// Replays a segment's actions on a twin of the collector's environments, normalising and
    /// scaling as `stats_update` says from the published statistics, and checks every
    /// observation and reward the segment holds against that. Returns the statistics reached.
    fn replay(
        segment: &Segment,
        cfg: &Config,
        seed: u64,
        mut obs_stats: RunningMeanStd,
        mut return_stats: RunningMeanStd,
    ) -> (RunningMeanStd, RunningMeanStd) {
        let per_step = cfg.stats_update == StatsUpdate::Step;
        let mut twin =
            VecEnv::new(cfg.env, cfg.num_envs, seed, &Assets::locate().unwrap()).unwrap();
        let (n_envs, obs_dim, act_dim) = (twin.num_envs(), twin.obs_dim(), twin.act_dim());
        let (low, high) = twin.action_bounds();
        let (low, high) = (low.to_vec(), high.to_vec());
        let mut returns = vec![0.0; n_envs];
        let mut expected = vec![0.0f32; n_envs * obs_dim];
        for t in 0..segment.steps {
            if per_step {
                obs_stats.update_batch(twin.obs(), n_envs);
            }
            let norm = ObsNormalizer {
                stats: obs_stats.clone(),
                clip: cfg.obs_clip,
                enabled: true,
            };
            norm.normalize(twin.obs(), &mut expected);
            let rows = t * n_envs * obs_dim..(t + 1) * n_envs * obs_dim;
            assert_eq!(
                &segment.obs[rows],
                &expected[..],
                "observations of step {t}"
            );
            let actions: Vec<f64> = segment.actions
                [t * n_envs * act_dim..(t + 1) * n_envs * act_dim]
                .iter()
                .enumerate()
                .map(|(i, a)| (*a as f64).clamp(low[i % act_dim], high[i % act_dim]))
                .collect();
            twin.step(&actions).unwrap();
            for (ret, r) in returns.iter_mut().zip(twin.rewards()) {
                *ret = *ret * cfg.gamma + r;
            }
            if per_step {
                return_stats.update_batch(&returns, n_envs);
            }
            let std = RewardScaler::std_of(&return_stats);
            for (e, r) in twin.rewards().iter().enumerate() {
                let scaled = (r / std).clamp(-cfg.reward_clip, cfg.reward_clip) as f32;
                assert_eq!(
                    segment.rewards[t * n_envs + e],
                    scaled,
                    "reward of step {t}, env {e}"
                );
                if twin.terminated()[e] || twin.truncated()[e] {
                    returns[e] = 0.0;
                }
            }
        }
        (obs_stats, return_stats)
    }

    fn collect(stats_update: &str) -> (Config, Segment, RunningMeanStd, RunningMeanStd, Collector) {
        let settings = [
            "env=Hopper-v4".into(),
            "num_envs=2".into(),
            format!("stats_update={stats_update}"),
        ];
        let cfg = Config::load(None, &settings).unwrap();
        let mut collector = Collector::new(&cfg, 3, 4).unwrap();
        let obs_stats = RunningMeanStd {
            mean: (0..11).map(|j| 0.1 * j as f64).collect(),
            var: vec![0.5; 11],
            count: 40.0,
        };
        let return_stats = RunningMeanStd {
            mean: vec![2.0],
            var: vec![9.0],
            count: 40.0,
        };
        let contents = Contents {
            arrays: weights::export(&collector.vs, &obs_stats, &return_stats),
            metadata: HashMap::new(),
        };
        collector.set_weights(1, &contents).unwrap();
        let segment = collector.collect(200).unwrap();
        assert!(
            segment.terminated.iter().any(|t| *t),
            "200 steps of a fresh Hopper policy end some episodes"
        );
        (cfg, segment, obs_stats, return_stats, collector)
    }

    #[test]
    fn per_iteration_statistics_stay_as_published() {
        let (cfg, segment, obs_stats, return_stats, collector) = collect("iteration");
        let (obs_after, return_after) =
            replay(&segment, &cfg, 3, obs_stats.clone(), return_stats.clone());
        assert_eq!((obs_after, return_after), (obs_stats.clone(), return_stats));
        assert_eq!(collector.obs_norm.stats, obs_stats);
    }

    #[test]
    fn per_step_statistics_fold_in_each_step_and_meet_the_learners() {
        let (cfg, segment, obs_stats, return_stats, collector) = collect("step");
        let (obs_after, return_after) =
            replay(&segment, &cfg, 3, obs_stats.clone(), return_stats.clone());
        assert!(obs_after.count > obs_stats.count && return_after.count > return_stats.count);
        // What the learner holds after folding the segment in, against what the collector reached.
        let mut learner_obs = obs_stats;
        learner_obs.merge(&segment.obs_stats);
        let mut learner_returns = return_stats;
        learner_returns.merge(&segment.return_stats);
        let close = |a: &RunningMeanStd, b: &RunningMeanStd| {
            a.count == b.count
                && a.mean
                    .iter()
                    .chain(&a.var)
                    .zip(b.mean.iter().chain(&b.var))
                    .all(|(x, y)| (x - y).abs() <= 1e-9 * (1.0 + y.abs()))
        };
        assert!(
            close(&learner_obs, &collector.obs_norm.stats),
            "{learner_obs:?} against {:?}",
            collector.obs_norm.stats
        );
        assert!(close(&learner_returns, &collector.reward_scaler.stats));
    }
}
