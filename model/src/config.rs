//! Every hyperparameter of a training run in one struct, readable from TOML and overridable
//! key by key (`--set key=value` on the command line). Defaults are PPO2's MuJoCo setting.

use std::path::Path;

use anyhow::{Context, Result, bail};
use ptn_tasks::TaskId;
use serde::{Deserialize, Serialize};

/// Which learning algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// Separate 3×128 tanh actor and critic, the usual clipped objective.
    Ppo,
    /// Policy Prediction Network: Eq. (1), overshooting objectives plus a depth-d value term.
    Ppn,
    /// Policy Tree Network: PPN's objectives weighted by β (β₀ = d, β_{i>0} = 1), no extra term.
    Ptn,
}

impl std::str::FromStr for Algo {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ppo" => Ok(Algo::Ppo),
            "ppn" => Ok(Algo::Ppn),
            "ptn" => Ok(Algo::Ptn),
            _ => Err(format!("unknown algorithm '{s}'; known: ppo, ppn, ptn")),
        }
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algo::Ppo => "ppo",
            Algo::Ppn => "ppn",
            Algo::Ptn => "ptn",
        })
    }
}

/// How a run's linear layers' weights start (biases start alike in both: uniform within
/// ±1/√fan_in).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WeightInit {
    /// tch's default, Kaiming uniform with ReLU's gain: within ±√(6/fan_in). Every run before
    /// this setting existed started so, the committed reproduction grid among them.
    KaimingRelu,
    /// PyTorch's `nn.Linear` default, within ±1/√fan_in (√6 ≈ 2.45× narrower): what the
    /// paper's PyTorch implementation starts from.
    Pytorch,
}

/// The name a configuration file gives it.
impl std::fmt::Display for WeightInit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            WeightInit::KaimingRelu => "kaiming-relu",
            WeightInit::Pytorch => "pytorch",
        })
    }
}

/// When the statistics that normalise observations and scale rewards move.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StatsUpdate {
    /// A collector acts with the statistics published with its weights, fixed for the
    /// version; the learner folds in what the segments saw for the next one. Every run before
    /// this setting existed updated so.
    Iteration,
    /// A collector also folds each step's observations into its copy before normalising them,
    /// and each step's discounted returns before scaling its rewards, as baselines'
    /// `VecNormalize` does. With one collector the learner ends the iteration holding the
    /// statistics the collector reached.
    Step,
}

/// How many threads a minibatch step runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpdateThreads {
    /// This many on every step.
    Exactly(usize),
    /// The faster of 1 and this many, timed on the run's own steps, first and then now and
    /// again (`update_threads = 0` on a machine of several cores).
    FasterOf(usize),
}

impl UpdateThreads {
    /// The most threads a step may run on.
    pub fn most(self) -> usize {
        match self {
            UpdateThreads::Exactly(n) | UpdateThreads::FasterOf(n) => n,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Task, as Gymnasium names it.
    #[serde(with = "task_name")]
    pub env: TaskId,
    pub algo: Algo,
    /// Training depth d of the overshooting objectives (PPN, PTN; ignored by PPO).
    pub depth: usize,
    pub seed: u64,
    /// Environment steps of the whole run.
    pub total_steps: u64,
    /// Environments stepped together; each contributes n / num_envs steps an iteration.
    pub num_envs: usize,
    /// n: environment steps collected per iteration.
    pub steps_per_iteration: usize,
    /// K: passes over the collected steps per iteration.
    pub epochs: usize,
    /// M: samples per gradient step.
    pub minibatch_size: usize,
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to zero over the run.
    pub anneal_lr: bool,
    pub adam_epsilon: f64,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// ε of the clipped ratio and of the grounded value and reward clipping.
    pub clip_epsilon: f64,
    /// α_v
    pub value_coef: f64,
    /// α_r
    pub reward_coef: f64,
    /// α_h
    pub entropy_coef: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Normalise advantages to zero mean, unit variance over each iteration's batch.
    pub normalize_advantages: bool,
    /// Normalise observations by running mean/variance, then clip to ±obs_clip.
    pub normalize_observations: bool,
    pub obs_clip: f64,
    /// Scale rewards by the running std of the discounted return, then clip to ±reward_clip.
    pub scale_rewards: bool,
    pub reward_clip: f64,
    /// `iteration` or `step`: see [`StatsUpdate`].
    pub stats_update: StatsUpdate,
    /// Width of the hidden layers.
    pub hidden_dim: usize,
    /// Width of PTN/PPN's abstract state.
    pub latent_dim: usize,
    /// Write a checkpoint every this many iterations (and at the end).
    pub checkpoint_every: usize,
    /// Evaluate the test policies every this many iterations (and at the end); 0 turns it off.
    /// The model-free mean policy always, the paper's tree policy (π-Q, d = 2, b = 5, λ = 0.95)
    /// for PTN and PPN.
    pub eval_every: usize,
    /// Episodes per test policy in each evaluation.
    pub eval_episodes: usize,
    /// libtorch intra-op threads; 1 is fastest for these small networks. Each of an update's
    /// `update_threads` runs this many: a run warns when they outnumber the cores.
    pub torch_threads: usize,
    /// Threads of one minibatch step. PTN's and PPN's each take a share of the minibatch's
    /// rows, and their gradients are summed into one Adam step (the same update up to float
    /// rounding); PPO's actor and critic take one thread each (the same update exactly), so
    /// PPO uses two at most. The sum and the Adam step are shared over the same threads, by
    /// slices of the optimiser's buffers, which changes no float. 0 times one thread against
    /// the machine's cores (at most 2: at M = 64 more shares would be too small to pay for
    /// their threads) on the run's own minibatch steps, each up to the end of its Adam step,
    /// and runs on the faster, since which is faster differs from machine to
    /// machine (`ptn bench learner` shows both). Its steps give the floats the most threads
    /// give, whichever count takes them: one thread takes the shares in turn, about a tenth
    /// slower than `update_threads = 1`, which takes a minibatch whole.
    pub update_threads: usize,
    /// Factor on the model-free policy's output layer (weights and bias) at initialisation:
    /// 1 keeps libtorch's default init, as the paper; CleanRL's PPO starts its action means
    /// near zero (orthogonal init with gain 0.01), which 0.01 approximates.
    pub policy_init_scale: f64,
    /// How the linear layers' weights start: `pytorch` (PyTorch's default, the paper's) or
    /// `kaiming-relu` (tch's default). Runs whose saved configuration has no `weight_init`
    /// were trained before the setting existed and started from `kaiming-relu`; it matters
    /// only when a network is created, never on resuming one.
    pub weight_init: WeightInit,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            env: TaskId::Hopper,
            algo: Algo::Ptn,
            depth: 2,
            seed: 0,
            total_steps: 1_000_000,
            num_envs: 1,
            steps_per_iteration: 2048,
            epochs: 10,
            minibatch_size: 64,
            learning_rate: 3e-4,
            anneal_lr: true,
            adam_epsilon: 1e-5,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_epsilon: 0.2,
            value_coef: 0.5,
            reward_coef: 0.5,
            entropy_coef: 0.0,
            max_grad_norm: 0.5,
            normalize_advantages: true,
            normalize_observations: true,
            obs_clip: 10.0,
            scale_rewards: true,
            reward_clip: 10.0,
            stats_update: StatsUpdate::Iteration,
            hidden_dim: 128,
            latent_dim: 128,
            checkpoint_every: 10,
            eval_every: 25,
            eval_episodes: 5,
            torch_threads: 1,
            update_threads: 0,
            policy_init_scale: 1.0,
            weight_init: WeightInit::Pytorch,
        }
    }
}

/// The widest hidden or latent layer a configuration may ask for (the paper's is 128).
const MAX_WIDTH: usize = 8192;

/// The most steps of one iteration (2²⁰): Humanoid's observations alone then fill 1.6 GB.
const MAX_ITERATION_STEPS: usize = 1 << 20;

/// The largest configuration file read (every setting takes a few kB): a wrong file gets an
/// error, not minutes of parsing and an error as long as the file.
const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The largest learning rate accepted: Adam's steps are about this long, and past 1 they
/// throw the weights out of any range a policy works in.
const MAX_LEARNING_RATE: f64 = 1.0;

/// The most a loss term's coefficient or `policy_init_scale` may be: a thousand times any
/// setting a run learns with, where larger ones fail only later, each step's f32 loss (or the
/// initial weights) overflowing into a run that trains nothing.
const MAX_FACTOR: f64 = 1e3;

/// A configuration file's settings.
fn read_table(path: &Path) -> Result<toml::Table> {
    let text = ptn_process::read_small_file(path, MAX_CONFIG_BYTES)
        .map_err(|e| anyhow::anyhow!("reading config: {e}"))?;
    text.parse::<toml::Table>()
        .with_context(|| format!("config {} is not valid TOML", path.display()))
}

/// Fills in what a saved configuration without a later setting ran with.
fn as_saved(table: &mut toml::Table) {
    table
        .entry("weight_init")
        .or_insert_with(|| WeightInit::KaimingRelu.to_string().into());
}

/// The setting a `key=value` override names (the whole item where it has no `=`).
pub fn override_key(item: &str) -> &str {
    item.split_once('=').map_or(item, |(key, _)| key).trim()
}

/// A float as an error message gives it: in exponent form where the plain one would run to
/// hundreds of digits (1e308) or hide the value in zeros.
fn shown(value: f64) -> String {
    if value != 0.0 && value.is_finite() && !(1e-6..1e9).contains(&value.abs()) {
        format!("{value:e}")
    } else {
        value.to_string()
    }
}

impl Config {
    /// A run's saved `config.toml` with `overrides`, read as the run was (see
    /// [`Config::from_saved`]).
    pub fn load_saved(path: &Path, overrides: &[String]) -> Result<Config> {
        let mut table = read_table(path)?;
        as_saved(&mut table);
        Config::from_table(table, overrides, Some(path))
    }

    /// A run's saved `config.toml` for resuming its checkpoint, with `overrides`: a setting
    /// the file lacks (cut short or edited by hand) is the one the checkpoint was `trained`
    /// with, not today's default. Returns the settings so taken.
    pub fn load_for_resume(
        path: &Path,
        trained: &Config,
        overrides: &[String],
    ) -> Result<(Config, Vec<String>)> {
        let mut table = read_table(path)?;
        let mut taken = Vec::new();
        for (key, value) in trained.to_table() {
            if !table.contains_key(&key) {
                taken.push(key.clone());
                table.insert(key, value);
            }
        }
        Ok((Config::from_table(table, overrides, Some(path))?, taken))
    }

    /// A configuration saved with a run or a checkpoint, read as the run was: a saved
    /// configuration holds every setting, so one without `weight_init` was written before
    /// that setting existed, when every run started from [`WeightInit::KaimingRelu`] (today's
    /// default is PyTorch's).
    pub fn from_saved(text: &str) -> Result<Config> {
        let mut table = text
            .parse::<toml::Table>()
            .context("a saved configuration is not valid TOML")?;
        as_saved(&mut table);
        Config::from_table(table, &[], None)
    }

    /// Builds a config from an optional TOML file and `key=value` overrides (values in TOML
    /// syntax; bare words are taken as strings), then validates it.
    pub fn load(file: Option<&Path>, overrides: &[String]) -> Result<Config> {
        let table = match file {
            Some(path) => read_table(path)?,
            None => toml::Table::new(),
        };
        Config::from_table(table, overrides, file)
    }

    /// The settings of `table` (read from `file`, where there is one) with `overrides` over
    /// them, validated. A setting of the wrong type or name is said to come from the file or
    /// from the command line.
    fn from_table(
        mut table: toml::Table,
        overrides: &[String],
        file: Option<&Path>,
    ) -> Result<Config> {
        let mut overridden = std::collections::HashSet::new();
        for item in overrides {
            let (key, value) = item
                .split_once('=')
                .with_context(|| format!("override '{item}' is not key=value"))?;
            let key = key.trim();
            let value = value.trim();
            anyhow::ensure!(
                !key.is_empty(),
                "override '{item}' names no setting before its '='"
            );
            // Only the last would count.
            anyhow::ensure!(
                !overridden.contains(key),
                "override '{item}': {key} is given twice; give it once"
            );
            // One TOML value, or else a bare word: never the first of several lines.
            let parsed = format!("v = {value}")
                .parse::<toml::Table>()
                .ok()
                .filter(|t| t.len() == 1)
                .and_then(|mut t| t.remove("v"));
            let parsed = match parsed {
                Some(parsed) => parsed,
                None if value.parse::<f64>().is_ok_and(f64::is_infinite) => anyhow::bail!(
                    "override '{item}': {value} is beyond the range of a 64-bit float"
                ),
                None if value.parse::<i128>().is_ok() => anyhow::bail!(
                    "override '{item}': {value} is beyond TOML's integers (at most {})",
                    i64::MAX
                ),
                None => toml::Value::String(value.to_owned()),
            };
            // Every setting is one value: a table's error would come from inside the table,
            // naming none of it.
            let many = match parsed {
                toml::Value::Table(_) => Some("a table"),
                toml::Value::Array(_) => Some("an array"),
                _ => None,
            };
            if let Some(many) = many {
                anyhow::bail!(
                    "override '{item}': {key} takes one number, word or true/false, not {many}"
                );
            }
            table.insert(key.to_owned(), parsed);
            overridden.insert(key.to_owned());
        }
        // Through a document, so that a wrong value's position names its key.
        let text = toml::to_string(&table).context("writing the settings as TOML")?;
        let config: Config = toml::from_str(&text).map_err(|err| {
            // The key of the line the error is on, and whether it is the value that is wrong
            // (an unknown key's message names the key itself).
            let line = err.span().and_then(|span| {
                let line_start = text[..span.start].rfind('\n').map_or(0, |i| i + 1);
                let line = text[line_start..].lines().next()?;
                let (key, _) = line.split_once('=')?;
                Some((key.trim().to_owned(), span.start > line_start + key.len()))
            });
            let origin = match (&line, file) {
                (Some((key, _)), _) if overridden.contains(key) => {
                    " (from the command line)".into()
                }
                (_, Some(path)) => format!(" (in {})", path.display()),
                _ => String::new(),
            };
            match line {
                Some((key, true)) => {
                    anyhow::anyhow!("invalid config: {key}: {}{origin}", err.message())
                }
                _ => anyhow::anyhow!("invalid config: {}{origin}", err.message()),
            }
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Rejects settings that cannot run, naming the field.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("total_steps", self.total_steps as f64),
            ("num_envs", self.num_envs as f64),
            ("steps_per_iteration", self.steps_per_iteration as f64),
            ("epochs", self.epochs as f64),
            ("minibatch_size", self.minibatch_size as f64),
            ("learning_rate", self.learning_rate),
            ("adam_epsilon", self.adam_epsilon),
            ("clip_epsilon", self.clip_epsilon),
            ("max_grad_norm", self.max_grad_norm),
            ("obs_clip", self.obs_clip),
            ("reward_clip", self.reward_clip),
            ("hidden_dim", self.hidden_dim as f64),
            ("latent_dim", self.latent_dim as f64),
            ("checkpoint_every", self.checkpoint_every as f64),
            ("eval_episodes", self.eval_episodes as f64),
            ("torch_threads", self.torch_threads as f64),
            ("policy_init_scale", self.policy_init_scale),
        ];
        for (name, value) in positive {
            if value.is_nan() || value <= 0.0 || value.is_infinite() {
                bail!("{name} must be a positive number, got {}", shown(value));
            }
        }
        if self.learning_rate > MAX_LEARNING_RATE {
            bail!(
                "learning_rate must be at most {MAX_LEARNING_RATE}, got {}",
                shown(self.learning_rate)
            );
        }
        for (name, value) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&value) {
                bail!("{name} must lie in [0, 1], got {}", shown(value));
            }
        }
        for (name, value) in [
            ("value_coef", self.value_coef),
            ("reward_coef", self.reward_coef),
            ("entropy_coef", self.entropy_coef),
        ] {
            if value.is_nan() || value < 0.0 || value.is_infinite() {
                bail!("{name} must be a non-negative number, got {}", shown(value));
            }
        }
        for (name, value) in [
            ("value_coef", self.value_coef),
            ("reward_coef", self.reward_coef),
            ("entropy_coef", self.entropy_coef),
            ("policy_init_scale", self.policy_init_scale),
        ] {
            if value > MAX_FACTOR {
                bail!("{name} must be at most {MAX_FACTOR}, got {}", shown(value));
            }
        }
        // A configuration also arrives with published weights and is sized from before any
        // shape is compared: 131 072 wide would ask for 64 GiB a layer.
        for (name, width) in [
            ("hidden_dim", self.hidden_dim),
            ("latent_dim", self.latent_dim),
        ] {
            if width > MAX_WIDTH {
                bail!("{name} must be at most {MAX_WIDTH}, got {width}");
            }
        }
        // Sizes a typo would turn into gigabytes of buffers, or a pool of threads no machine
        // has, before the first step.
        for (name, value, most) in [
            (
                "steps_per_iteration",
                self.steps_per_iteration,
                MAX_ITERATION_STEPS,
            ),
            ("torch_threads", self.torch_threads, 1024),
            ("eval_episodes", self.eval_episodes, 1000),
        ] {
            if value > most {
                bail!("{name} must be at most {most}, got {value}");
            }
        }
        if self.algo != Algo::Ppo && !(1..=16).contains(&self.depth) {
            bail!(
                "depth must lie in 1..=16 for {}, got {}",
                self.algo,
                self.depth
            );
        }
        if !self.steps_per_iteration.is_multiple_of(self.num_envs) {
            bail!(
                "steps_per_iteration ({}) must be a multiple of num_envs ({})",
                self.steps_per_iteration,
                self.num_envs
            );
        }
        if self.total_steps < self.steps_per_iteration as u64 {
            bail!(
                "total_steps ({}) must be at least steps_per_iteration ({})",
                self.total_steps,
                self.steps_per_iteration
            );
        }
        if self.algo != Algo::Ppo && self.update_threads > self.minibatch_size {
            bail!(
                "update_threads ({}) must not exceed minibatch_size ({}): each of {}'s threads takes a share of a minibatch's rows",
                self.update_threads,
                self.minibatch_size,
                self.algo
            );
        }
        if self.minibatch_size > self.steps_per_iteration {
            bail!(
                "minibatch_size ({}) must not exceed steps_per_iteration ({})",
                self.minibatch_size,
                self.steps_per_iteration
            );
        }
        Ok(())
    }

    /// The threads of a minibatch step, `update_threads` resolved on this machine (PPO's
    /// step has two to give work to, its actor and its critic).
    pub fn minibatch_threads(&self) -> UpdateThreads {
        let most = |n: usize| match self.algo {
            Algo::Ppo => n.min(2),
            _ => n,
        };
        match self.update_threads {
            0 => match std::thread::available_parallelism().map_or(1, |n| n.get().min(2)) {
                1 => UpdateThreads::Exactly(1),
                n => UpdateThreads::FasterOf(n),
            },
            n => UpdateThreads::Exactly(most(n)),
        }
    }

    /// Why one update would oversubscribe `cores`, if it would: up to
    /// `minibatch_threads().most()` threads, each running libtorch's `torch_threads`, contend
    /// for the cores and run the update slower than fewer threads would.
    pub fn thread_warning(&self, cores: usize) -> Option<String> {
        let most = self.minibatch_threads().most();
        let threads = most * self.torch_threads;
        (threads > cores).then(|| {
            format!(
                "update_threads = {most} × torch_threads = {} makes {threads} threads for one update on {cores} cores; \
                 they contend and the update runs slower (set torch_threads = 1)",
                self.torch_threads
            )
        })
    }

    /// Steps each environment takes per iteration (T).
    pub fn horizon(&self) -> usize {
        self.steps_per_iteration / self.num_envs
    }

    /// Iterations of the whole run: whole iterations that fit in `total_steps`.
    pub fn iterations(&self) -> u64 {
        self.total_steps / self.steps_per_iteration as u64
    }

    /// The steps a run trains: `total_steps` in whole iterations.
    pub fn planned_steps(&self) -> u64 {
        self.iterations() * self.steps_per_iteration as u64
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }

    fn to_table(&self) -> toml::Table {
        toml::Table::try_from(self).expect("config serialises")
    }

    /// The settings in which `other` differs from this configuration, as (key, this value,
    /// other's value) in TOML syntax.
    pub fn differences(&self, other: &Config) -> Vec<(String, String, String)> {
        let (mine, theirs) = (self.to_table(), other.to_table());
        mine.into_iter()
            .filter_map(|(key, value)| {
                let other = theirs.get(&key)?;
                (*other != value).then(|| (key, value.to_string(), other.to_string()))
            })
            .collect()
    }
}

mod task_name {
    use ptn_tasks::TaskId;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(task: &TaskId, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(task.name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<TaskId, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_file_past_a_megabyte_is_refused_unread() {
        let file = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(file.path(), vec![b'#'; (MAX_CONFIG_BYTES + 1) as usize]).unwrap();
        let err = format!("{:#}", Config::load(Some(file.path()), &[]).unwrap_err());
        assert!(err.contains("is longer than 1048576 bytes"), "{err}");
    }

    #[test]
    fn a_saved_config_without_weight_init_started_from_kaiming_relu() {
        let dir = tempfile::tempdir().unwrap();
        let saved = dir.path().join("config.toml");
        let mut table: toml::Table =
            toml::from_str(&toml::to_string(&Config::default()).unwrap()).unwrap();
        assert_eq!(Config::default().weight_init, WeightInit::Pytorch);
        std::fs::write(&saved, toml::to_string(&table).unwrap()).unwrap();
        assert_eq!(
            Config::load_saved(&saved, &[]).unwrap().weight_init,
            WeightInit::Pytorch
        );
        table.remove("weight_init");
        std::fs::write(&saved, toml::to_string(&table).unwrap()).unwrap();
        assert_eq!(
            Config::load_saved(&saved, &[]).unwrap().weight_init,
            WeightInit::KaimingRelu
        );
        let set = ["weight_init=pytorch".to_owned()];
        assert_eq!(
            Config::load_saved(&saved, &set).unwrap().weight_init,
            WeightInit::Pytorch,
            "an override still wins"
        );
        // A checkpoint's configuration reads alike.
        assert_eq!(
            Config::from_saved(&toml::to_string(&table).unwrap())
                .unwrap()
                .weight_init,
            WeightInit::KaimingRelu
        );
        // A file the user writes still takes today's default.
        assert_eq!(
            Config::load(Some(&saved), &[]).unwrap().weight_init,
            WeightInit::Pytorch
        );
    }

    #[test]
    fn a_weight_init_prints_as_its_configuration_name() {
        for init in [WeightInit::KaimingRelu, WeightInit::Pytorch] {
            let set = format!("weight_init={init}");
            assert_eq!(Config::load(None, &[set]).unwrap().weight_init, init);
        }
    }

    #[test]
    fn defaults_are_ppo2_mujoco() {
        let c = Config::default();
        assert_eq!(
            (c.steps_per_iteration, c.epochs, c.minibatch_size),
            (2048, 10, 64)
        );
        assert_eq!(
            (c.learning_rate, c.gamma, c.gae_lambda, c.clip_epsilon),
            (3e-4, 0.99, 0.95, 0.2)
        );
        assert_eq!(c.depth, 2);
        c.validate().unwrap();
    }

    #[test]
    fn a_wrong_setting_is_said_to_come_from_the_file_or_the_command_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "bogus = 1\nepochs = 4\n").unwrap();
        let err = Config::load(Some(&path), &[]).unwrap_err().to_string();
        assert!(err.contains("unknown field `bogus`"), "{err}");
        assert!(err.ends_with(&format!("(in {})", path.display())), "{err}");
        std::fs::write(&path, "epochs = \"four\"\n").unwrap();
        let err = Config::load(Some(&path), &[]).unwrap_err().to_string();
        assert!(err.starts_with("invalid config: epochs: "), "{err}");
        assert!(err.ends_with(&format!("(in {})", path.display())), "{err}");
        std::fs::write(&path, "epochs = 4\n").unwrap();
        for item in ["bogus2=1", "epochs=four"] {
            let err = Config::load(Some(&path), &[item.into()])
                .unwrap_err()
                .to_string();
            assert!(err.ends_with("(from the command line)"), "{item}: {err}");
        }
    }

    #[test]
    fn file_and_overrides_combine_and_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "env = \"InvertedPendulum-v4\"\nepochs = 4\n").unwrap();
        let c = Config::load(
            Some(&path),
            &[
                "algo=ppo".into(),
                "learning_rate = 1e-3".into(),
                "weight_init=kaiming-relu".into(),
                "stats_update=step".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.env, TaskId::InvertedPendulum);
        assert_eq!(c.epochs, 4);
        assert_eq!(c.algo, Algo::Ppo);
        assert_eq!(c.learning_rate, 1e-3);
        assert_eq!(c.weight_init, WeightInit::KaimingRelu);
        assert_eq!(c.stats_update, StatsUpdate::Step);
        let fresh = Config::load(None, &["algo=ppo".into()]).unwrap();
        assert_eq!(
            (fresh.weight_init, fresh.stats_update),
            (WeightInit::Pytorch, StatsUpdate::Iteration),
            "a new run's defaults"
        );
        let again: Config = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn more_update_threads_than_cores_are_warned_of() {
        let load = |items: &[&str]| {
            Config::load(
                None,
                &items.iter().map(|i| i.to_string()).collect::<Vec<_>>(),
            )
            .unwrap()
        };
        let both = load(&["update_threads=2", "torch_threads=2"]);
        let warning = both.thread_warning(2).expect("4 threads on 2 cores");
        assert!(
            warning.contains("makes 4 threads for one update on 2 cores"),
            "{warning}"
        );
        assert_eq!(both.thread_warning(4), None);
        assert_eq!(load(&["update_threads=2"]).thread_warning(2), None);
        assert!(
            load(&["update_threads=1", "torch_threads=3"])
                .thread_warning(2)
                .is_some()
        );
    }

    #[test]
    fn update_threads_zero_picks_at_most_two() {
        let auto = Config::default();
        assert_eq!(auto.update_threads, 0);
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let expected = match cores {
            1 => UpdateThreads::Exactly(1),
            _ => UpdateThreads::FasterOf(2),
        };
        assert_eq!(auto.minibatch_threads(), expected, "on {cores} cores");
        let three = Config::load(None, &["update_threads=3".to_owned()]).unwrap();
        assert_eq!(three.minibatch_threads(), UpdateThreads::Exactly(3));
        // PPO's step splits into its actor and its critic, no further and not by rows, so
        // it needs no more rows than threads.
        let ppo = ["algo=ppo", "update_threads=3", "minibatch_size=2"].map(str::to_owned);
        let ppo = Config::load(None, &ppo).unwrap().minibatch_threads();
        assert_eq!(ppo, UpdateThreads::Exactly(2));
        // A key given twice is refused: only the last would count.
        let twice = ["update_threads=2", "update_threads = 1"].map(str::to_owned);
        let err = Config::load(None, &twice).unwrap_err().to_string();
        assert!(err.contains("update_threads is given twice"), "{err}");
    }

    #[test]
    fn bad_settings_name_the_field() {
        let cases = [
            ("epoch=3", "unknown field `epoch`"),
            ("env=Pendulum-v1", "unknown task 'Pendulum-v1'"),
            ("algo=a2c", "unknown variant `a2c`"),
            (
                "weight_init=xavier",
                "invalid config: weight_init: unknown variant `xavier`",
            ),
            (
                "stats_update=episode",
                "invalid config: stats_update: unknown variant `episode`",
            ),
            (
                "policy_init_scale=0",
                "policy_init_scale must be a positive number",
            ),
            ("gamma=1.5", "gamma must lie in [0, 1]"),
            ("learning_rate=0", "learning_rate must be a positive number"),
            (
                "learning_rate=16",
                "learning_rate must be at most 1, got 16",
            ),
            // Not all 309 digits.
            (
                "learning_rate=1e308",
                "learning_rate must be at most 1, got 1e308",
            ),
            (
                "value_coef=-1e-30",
                "value_coef must be a non-negative number, got -1e-30",
            ),
            ("depth=0", "depth must lie in 1..=16"),
            (
                "hidden_dim=131072",
                "hidden_dim must be at most 8192, got 131072",
            ),
            (
                "latent_dim=9000",
                "latent_dim must be at most 8192, got 9000",
            ),
            ("num_envs=3", "must be a multiple of num_envs (3)"),
            (
                "steps_per_iteration=2000000",
                "steps_per_iteration must be at most 1048576, got 2000000",
            ),
            (
                "torch_threads=100000",
                "torch_threads must be at most 1024, got 100000",
            ),
            (
                "eval_episodes=4000000000",
                "eval_episodes must be at most 1000, got 4000000000",
            ),
            (
                "minibatch_size=4096",
                "minibatch_size (4096) must not exceed",
            ),
            (
                "total_steps=100",
                "total_steps (100) must be at least steps_per_iteration (2048)",
            ),
            ("epochs=-1", "invalid config: epochs: "),
            (
                "epochs=abc",
                "invalid config: epochs: invalid type: string \"abc\"",
            ),
            ("no_equals_sign", "is not key=value"),
            ("=1", "override '=1' names no setting before its '='"),
            (
                "epochs=99999999999999999999",
                "99999999999999999999 is beyond TOML's integers (at most 9223372036854775807)",
            ),
            (
                "learning_rate=1e400",
                "override 'learning_rate=1e400': 1e400 is beyond the range of a 64-bit float",
            ),
            (
                "gamma=0.9\nepochs=3",
                "invalid config: gamma: invalid type: string \"0.9\\nepochs=3\"",
            ),
            (
                "update_threads=65",
                "update_threads (65) must not exceed minibatch_size (64)",
            ),
            ("update_threads=-2", "invalid config: update_threads: "),
            (
                "entropy_coef=1e300",
                "entropy_coef must be at most 1000, got 1e300",
            ),
            (
                "policy_init_scale=1e300",
                "policy_init_scale must be at most 1000",
            ),
            ("reward_coef=1001", "reward_coef must be at most 1000"),
            (
                "learning_rate={a=1}",
                "override 'learning_rate={a=1}': learning_rate takes one number, word or true/false, not a table",
            ),
            (
                "epochs=[1, 2]",
                "epochs takes one number, word or true/false, not an array",
            ),
        ];
        for (item, expected) in cases {
            let err = format!("{:#}", Config::load(None, &[item.to_owned()]).unwrap_err());
            assert!(err.contains(expected), "{item}: {err}");
        }
    }
}
