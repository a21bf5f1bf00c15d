//! The sampler side of Algorithm 2: N environments stepped with the behaviour policy π_θ' of
//! the latest weights, batched inference, and [`Segment`]s of T steps for the learner.
//!
//! Observations are normalised and rewards scaled with the statistics published with the
//! weights; the statistics of what was seen travel back in the segment, and the learner folds
//! them in for the next version. So every collector of one version normalises alike, however
//! many there are, and one collector reproduces the single-process trainer exactly.

use anyhow::Result;
use ptn_tasks::{Assets, VecEnv};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tch::{Device, nn};

use ptn_model::checkpoint::Contents;
use ptn_model::config::Config;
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

impl Collector {
    /// `cfg.num_envs` environments seeded from `env_seed`; action noise from `rng_seed`.
    /// Call [`Collector::set_weights`] before collecting.
    pub fn new(cfg: &Config, env_seed: u64, rng_seed: u64) -> Result<Collector> {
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
        Ok(Collector {
            obs_norm: ObsNormalizer::new(envs.obs_dim(), cfg.obs_clip, cfg.normalize_observations),
            reward_scaler: RewardScaler::new(
                cfg.num_envs,
                cfg.gamma,
                cfg.reward_clip,
                cfg.scale_rewards,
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
        self.reward_scaler.std = RewardScaler::std_of(&weights::stats(contents, "return_norm", 1)?);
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
