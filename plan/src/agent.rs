//! A trained policy loaded from a checkpoint, acting with one of the test policies: the
//! model-free mean action, a sample from π, or the decision-time tree (PTN/PPN models only);
//! and the evaluation of a test policy over episodes of its task.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail, ensure};
use ptn_tasks::{Assets, Episode, VecEnv};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tch::{Device, Tensor, nn};

use crate::helpers::{Block, PlanningHelpers, plan_block};
use crate::planner::{Plan, Search, TreeParams};
use ptn_model::checkpoint::{self, Contents};
use ptn_model::config::Config;
use ptn_model::implicit::ImplicitModel;
use ptn_model::networks::Model;
use ptn_model::policy_mean::{Activations, PolicyMean};
use ptn_model::weights;
use ptn_segment::normalize::ObsNormalizer;

/// How the agent turns an observation into an action at test time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TestPolicy {
    /// The model-free policy's mean action.
    Mean,
    /// A sample from the model-free policy.
    Sample,
    /// Decision-time planning with the implicit model.
    Tree(TreeParams),
}

/// What one call of [`Agent::act`] returns, row-major.
#[derive(Default)]
pub struct Acted {
    /// `[B, act_dim]` actions, unclipped.
    pub actions: Vec<f32>,
    /// Tree policy only: `[B, b, act_dim]` root branches' actions and `[B, b]` their values.
    pub root_actions: Vec<f32>,
    pub root_values: Vec<f32>,
}

impl Acted {
    /// A model-free answer: actions alone.
    fn actions(actions: Vec<f32>) -> Acted {
        Acted {
            actions,
            ..Acted::default()
        }
    }

    /// Appends the rows of `later` (an answer for the observations after these).
    pub fn append(&mut self, later: Acted) {
        self.actions.extend(later.actions);
        self.root_actions.extend(later.root_actions);
        self.root_values.extend(later.root_values);
    }
}

impl From<Plan> for Acted {
    fn from(plan: Plan) -> Acted {
        Acted {
            actions: plan.actions,
            root_actions: plan.root_actions,
            root_values: plan.root_values,
        }
    }
}

pub struct Agent {
    pub cfg: Config,
    /// The training iteration the weights come from.
    pub version: u64,
    /// Where they were loaded from.
    pub source: PathBuf,
    _vs: nn::VarStore,
    /// The network in libtorch, for the planning tables' batched experiments.
    model: Model,
    /// What acting runs: the policy's mean and, for PTN/PPN weights, the implicit model, in
    /// plain Rust (with the threads that plan large calls beside the caller).
    policy: PolicyMean,
    planning: Option<PlanningHelpers>,
    std: Vec<f32>,
    /// Buffers of finished calls, for the next ones (each call takes one set, so calls run
    /// at once).
    buffers: Mutex<Vec<Buffers>>,
    obs_norm: ObsNormalizer,
    obs_dim: usize,
    act_dim: usize,
}

/// Planning calls of at least this many leaves (rows × b^d) split their rows over the
/// CPU's cores: handing a block to a helper costs tens of microseconds, such a call
/// milliseconds.
const PARALLEL_LEAVES: u128 = 512;

/// One call's working memory.
#[derive(Default)]
struct Buffers {
    obs: Vec<f32>,
    activations: Activations,
    search: Search,
}

impl Agent {
    /// Loads a checkpoint file, or the latest checkpoint of a run folder.
    pub fn load(path: &Path) -> Result<Agent> {
        let file = checkpoint::resolve(path)?;
        let contents = checkpoint::read(&file)?;
        let cfg = Config::from_saved(contents.meta("config")?)
            .with_context(|| format!("{}: configuration", file.display()))?;
        let version = contents
            .iteration()
            .with_context(|| file.display().to_string())?
            .unwrap_or(0);
        Agent::from_contents(cfg, version, file, &contents)
    }

    /// An agent over weights already in memory (see [`ptn_model::weights::export`]).
    pub fn from_contents(
        cfg: Config,
        version: u64,
        source: PathBuf,
        contents: &Contents,
    ) -> Result<Agent> {
        let (obs_dim, act_dim) = (cfg.env.obs_dim(), cfg.env.act_dim());
        // Tasks of one observation width exist (Hopper-v4 and InvertedDoublePendulum-v4), so
        // a file labelled with the wrong one would load and then act in the wrong width.
        let saved_act_dim = contents.get("model.log_std")?.shape().first().copied();
        ensure!(
            saved_act_dim == Some(act_dim),
            "{}: the weights act in {} dimensions, but {} acts in {act_dim}; the file is not \
             a {} policy",
            source.display(),
            saved_act_dim.map_or("no".into(), |d| d.to_string()),
            cfg.env,
            cfg.env
        );
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Model::new(
            &vs.root(),
            cfg.algo,
            obs_dim,
            act_dim,
            cfg.hidden_dim,
            cfg.latent_dim,
        );
        let mut obs_norm = ObsNormalizer::new(obs_dim, cfg.obs_clip, cfg.normalize_observations);
        weights::import(&vs, &mut obs_norm, contents)
            .with_context(|| format!("loading {}", source.display()))?;
        let policy = PolicyMean::from_vars(&vs, cfg.algo)?;
        let planning = match model {
            Model::Tree(_) => Some(PlanningHelpers::new(Arc::new(ImplicitModel::from_vars(
                &vs,
            )?))),
            Model::Ppo(_) => None,
        };
        let std = Vec::<f32>::try_from(model.log_std().detach().exp())?;
        Ok(Agent {
            cfg,
            version,
            source,
            _vs: vs,
            model,
            policy,
            planning,
            std,
            buffers: Mutex::new(Vec::new()),
            obs_norm,
            obs_dim,
            act_dim,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Whether the model can plan (PTN and PPN models carry the implicit transition model).
    pub fn can_plan(&self) -> bool {
        matches!(self.model, Model::Tree(_))
    }

    /// The implicit model, for PTN/PPN weights.
    pub fn tree_net(&self) -> Option<&ptn_model::networks::TreeNet> {
        match &self.model {
            Model::Tree(net) => Some(net),
            Model::Ppo(_) => None,
        }
    }

    /// Normalised observations as the network sees them, `[rows, obs_dim]`.
    pub fn normalize(&self, raw_obs: &[f64]) -> Tensor {
        let mut normalized = vec![0.0f32; raw_obs.len()];
        self.obs_norm.normalize(raw_obs, &mut normalized);
        Tensor::from_slice(&normalized).view([-1, self.obs_dim as i64])
    }

    /// Acts on `rows` raw observations (row-major, `obs_dim` each), drawing any randomness from
    /// `rng`. The caller validates sizes and values.
    pub fn act(&self, raw_obs: &[f64], policy: &TestPolicy, rng: &mut ChaCha8Rng) -> Result<Acted> {
        ensure!(
            raw_obs.len().is_multiple_of(self.obs_dim) && !raw_obs.is_empty(),
            "observations must be rows of {}",
            self.obs_dim
        );
        let rows = raw_obs.len() / self.obs_dim;
        let mut buffers = self
            .buffers
            .lock()
            .expect("buffers")
            .pop()
            .unwrap_or_default();
        buffers.obs.resize(raw_obs.len(), 0.0);
        self.obs_norm.normalize(raw_obs, &mut buffers.obs);
        let acted = match policy {
            TestPolicy::Mean => Acted::actions(
                self.policy
                    .forward(&buffers.obs, rows, &mut buffers.activations)
                    .to_vec(),
            ),
            TestPolicy::Sample => {
                let mean = self
                    .policy
                    .forward(&buffers.obs, rows, &mut buffers.activations);
                let mut actions = vec![0.0; mean.len()];
                fill_normal(rng, &mut actions);
                for ((a, m), s) in actions.iter_mut().zip(mean).zip(self.std.iter().cycle()) {
                    *a = m + *a * s;
                }
                Acted::actions(actions)
            }
            TestPolicy::Tree(params) => {
                let Some(planning) = &self.planning else {
                    bail!(
                        "a {} model has no transition model to plan with",
                        self.cfg.algo
                    );
                };
                let threads = if rows as u128 * params.leaves() >= PARALLEL_LEAVES {
                    planning.cores().min(rows)
                } else {
                    1
                };
                if threads == 1 {
                    let plan = buffers.search.plan(
                        planning.model(),
                        &buffers.obs,
                        rows,
                        params,
                        &mut |z| fill_normal(rng, z),
                    );
                    plan.into()
                } else {
                    self.plan_in_parallel(planning, &mut buffers, rows, threads, params, rng)
                }
            }
        };
        self.buffers.lock().expect("buffers").push(buffers);
        Ok(acted)
    }

    /// Plans `rows` observations in `threads` blocks of rows at once, the first on this
    /// thread, the others on planning helpers, each block with a noise stream seeded from
    /// `rng` in block order (so a seed still decides every action).
    fn plan_in_parallel(
        &self,
        planning: &PlanningHelpers,
        buffers: &mut Buffers,
        rows: usize,
        threads: usize,
        params: &TreeParams,
        rng: &mut ChaCha8Rng,
    ) -> Acted {
        let block_rows = rows.div_ceil(threads);
        let mut pieces = buffers.obs.chunks(block_rows * self.obs_dim);
        let first = pieces.next().expect("a call has rows");
        let first_seed = rand::Rng::random(rng);
        let blocks: Vec<Block> = pieces
            .map(|piece| Block {
                obs: piece.to_vec(),
                rows: piece.len() / self.obs_dim,
                params: *params,
                seed: rand::Rng::random(rng),
            })
            .collect();
        let helpers = planning.lend(blocks.len());
        for (helper, block) in helpers.iter().zip(blocks) {
            helper.send(block);
        }
        let mut acted: Acted = plan_block(
            planning.model(),
            &mut buffers.search,
            first,
            first.len() / self.obs_dim,
            params,
            first_seed,
        )
        .into();
        for helper in &helpers {
            acted.append(helper.finish().into());
        }
        planning.give_back(helpers);
        acted
    }

    /// Runs `episodes` episodes of the agent's task with `policy` (environments seeded from
    /// `seed`, actions clipped to the box), calling `progress` after each finished episode and
    /// stopping early, with an error, once `cancel` is set.
    pub fn evaluate(
        &self,
        episodes: usize,
        seed: u64,
        policy: &TestPolicy,
        cancel: &AtomicBool,
        mut progress: impl FnMut(usize, &Episode),
    ) -> Result<Vec<Episode>> {
        ensure!(episodes > 0, "episodes must be positive");
        let assets = Assets::locate()?;
        let mut envs = VecEnv::new(self.cfg.env, episodes.min(8), seed, &assets)?;
        let (low, high) = envs.action_bounds();
        let (low, high) = (low.to_vec(), high.to_vec());
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe7a1);
        let mut clipped = vec![0.0f64; envs.num_envs() * self.act_dim];
        let mut finished = Vec::with_capacity(episodes);
        while finished.len() < episodes {
            if cancel.load(Ordering::Relaxed) {
                bail!(
                    "evaluation cancelled after {} of {episodes} episodes",
                    finished.len()
                );
            }
            let acted = self.act(envs.obs(), policy, &mut rng)?;
            for (i, a) in acted.actions.iter().enumerate() {
                let j = i % self.act_dim;
                clipped[i] = (*a as f64).clamp(low[j], high[j]);
            }
            envs.step(&clipped)?;
            for episode in envs.take_episodes() {
                if finished.len() < episodes {
                    finished.push(episode);
                    progress(finished.len(), &episode);
                }
            }
        }
        Ok(finished)
    }
}

pub(crate) fn fill_normal(rng: &mut ChaCha8Rng, z: &mut [f32]) {
    z.iter_mut().for_each(|z| *z = StandardNormal.sample(rng));
}

/// Mean and (population) standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    (
        mean,
        (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use ptn_segment::normalize::RunningMeanStd;

    #[test]
    fn weights_labelled_with_another_task_of_the_same_observation_width_are_refused() {
        // A Hopper-v4 network (11 observations, 3 actions) saved as InvertedDoublePendulum-v4
        // (11 observations, 1 action).
        let cfg = Config::load(None, &["env=InvertedDoublePendulum-v4".to_owned()]).unwrap();
        let vs = nn::VarStore::new(Device::Cpu);
        let _hopper = Model::new(&vs.root(), cfg.algo, 11, 3, cfg.hidden_dim, cfg.latent_dim);
        let contents = Contents {
            arrays: weights::export(&vs, &RunningMeanStd::new(11), &RunningMeanStd::new(1)),
            metadata: Default::default(),
        };
        let err = Agent::from_contents(cfg, 0, "hopper.safetensors".into(), &contents)
            .err()
            .expect("refused");
        assert!(
            err.to_string().contains(
                "the weights act in 3 dimensions, but InvertedDoublePendulum-v4 acts in 1"
            ),
            "{err:#}"
        );
    }
}
