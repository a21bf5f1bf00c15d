//! One task instance: Gymnasium's `*-v4` MuJoCo environment with its `TimeLimit`, in Rust.
//!
//! Each step follows Gymnasium's `MujocoEnv.do_simulation`: write the action into `ctrl`, run
//! `frame_skip` physics steps, then read positions, rewards and termination from the same
//! `mjData` fields the Python environment reads, in the same order.

use std::path::PathBuf;
use std::sync::Arc;

use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::task::{MAX_EPISODE_STEPS, TaskId};

/// What can go wrong when building or driving a task.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error(
        "task model directory is not set: run deploy/setup.sh, or point PTN_ASSETS_DIR at a \
         folder holding Gymnasium's MuJoCo model files"
    )]
    AssetsNotConfigured,
    #[error("model file {path} is missing (run deploy/setup.sh, or check PTN_ASSETS_DIR)")]
    ModelMissing { path: PathBuf },
    #[error("MuJoCo could not load {path}: {reason}")]
    ModelLoad { path: PathBuf, reason: String },
    #[error("{task}: action has {got} values, the task takes {expected}")]
    ActionWidth {
        task: TaskId,
        expected: usize,
        got: usize,
    },
    #[error("{task}: action value {index} is {value}, not a finite number")]
    NonFiniteAction {
        task: TaskId,
        index: usize,
        value: f64,
    },
    #[error("{task}: {field} has {got} values, the model has {expected}")]
    StateWidth {
        task: TaskId,
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error(
        "{task}: {field}[{index}] is {value:e}, outside ±{MAX_STATE:e}, where MuJoCo would \
         silently reset the simulation"
    )]
    StateOutOfRange {
        task: TaskId,
        field: &'static str,
        index: usize,
        value: f64,
    },
}

/// MuJoCo's `mjMAXVAL`: a step whose position or velocity leaves ±this resets the simulation
/// with a warning, so a state given from outside must lie within it.
const MAX_STATE: f64 = 1e10;

/// The folder holding Gymnasium's model files.
#[derive(Clone, Debug)]
pub struct Assets {
    dir: PathBuf,
}

impl Assets {
    /// `PTN_ASSETS_DIR` from the environment, else the folder `deploy/setup.sh` laid out when
    /// this binary was built.
    pub fn locate() -> Result<Assets, TaskError> {
        std::env::var_os("PTN_ASSETS_DIR")
            .map(PathBuf::from)
            .or_else(|| option_env!("PTN_ASSETS_DIR").map(PathBuf::from))
            .map(Assets::at)
            .ok_or(TaskError::AssetsNotConfigured)
    }

    pub fn at(dir: impl Into<PathBuf>) -> Assets {
        Assets { dir: dir.into() }
    }

    /// Loads the task's model; environments of one task can share it.
    pub fn load(&self, task: TaskId) -> Result<Arc<MjModel>, TaskError> {
        let path = self.dir.join(task.model_file());
        if !path.is_file() {
            return Err(TaskError::ModelMissing { path });
        }
        MjModel::from_xml(&path)
            .map(Arc::new)
            .map_err(|err| TaskError::ModelLoad {
                path,
                reason: err.to_string(),
            })
    }
}

/// Simulations of this process that MuJoCo found unstable (NaN, Inf or huge values) and
/// reset, as its warnings said.
static UNSTABLE_RESETS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many simulations of this process MuJoCo has found unstable and reset so far (it does
/// so inside a step, without an error: Gymnasium's tasks carry on from the reset state).
pub fn unstable_resets() -> u64 {
    UNSTABLE_RESETS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Sends MuJoCo's warnings (a simulation it found unstable and reset, a full contact
/// buffer) to stderr only, counting the resets: its default handler also appends them to
/// `MUJOCO_LOG.TXT` in whatever folder the process runs in.
fn route_warnings() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    unsafe extern "C" fn warn(message: *const std::ffi::c_char) {
        use std::io::Write as _;
        // SAFETY: MuJoCo passes a NUL-terminated message.
        let text = unsafe { std::ffi::CStr::from_ptr(message) }.to_string_lossy();
        if text.contains("simulation is unstable") {
            UNSTABLE_RESETS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        // Never a panic across the C boundary: a closed stderr loses the line.
        let _ = writeln!(std::io::stderr(), "MuJoCo warning: {text}");
    }
    // SAFETY: set once, before this process steps any simulation through this crate.
    ONCE.call_once(|| unsafe { mujoco_rs::mujoco_c::mju_user_warning = Some(warn) });
}

/// The outcome of one environment step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub reward: f64,
    /// The task reached a terminal state (fell over, pole dropped): do not bootstrap.
    pub terminated: bool,
    /// The 1000-step time limit ended the episode: bootstrap from the final observation.
    pub truncated: bool,
}

/// Reset noise added to the model's initial `qpos` or `qvel`.
#[derive(Clone, Copy)]
enum Noise {
    /// Uniform on `[-scale, scale)`.
    Uniform(f64),
    /// Normal with standard deviation `scale`.
    Normal(f64),
}

/// Reset noise of `(qpos, qvel)` for each task, as in Gymnasium's `reset_model`.
fn reset_noise(task: TaskId) -> (Noise, Noise) {
    use Noise::*;
    match task {
        TaskId::Hopper | TaskId::Walker2d => (Uniform(5e-3), Uniform(5e-3)),
        TaskId::Swimmer => (Uniform(0.1), Uniform(0.1)),
        TaskId::HalfCheetah | TaskId::InvertedDoublePendulum | TaskId::Ant => {
            (Uniform(0.1), Normal(0.1))
        }
        TaskId::InvertedPendulum => (Uniform(0.01), Uniform(0.01)),
        TaskId::Humanoid => (Uniform(1e-2), Uniform(1e-2)),
    }
}

/// One MuJoCo task with Gymnasium's time limit.
pub struct Env {
    task: TaskId,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    /// Seconds per environment step: timestep × frame skip.
    dt: f64,
    /// Ant's reward follows the torso body.
    torso_body: usize,
    rng: ChaCha8Rng,
    elapsed_steps: usize,
}

impl Env {
    /// Loads the task's model and makes one environment seeded with `seed`. Call
    /// [`Env::reset`] before stepping.
    pub fn open(task: TaskId, assets: &Assets, seed: u64) -> Result<Env, TaskError> {
        Ok(Env::new(task, assets.load(task)?, seed))
    }

    /// An environment over an already loaded model (see [`Assets::load`]).
    pub fn new(task: TaskId, model: Arc<MjModel>, seed: u64) -> Env {
        route_warnings();
        let data = MjData::new(model.clone());
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        // Gymnasium's action space is a float32 Box over the actuators' control ranges.
        let (action_low, action_high) = model
            .actuator_ctrlrange()
            .iter()
            .map(|[low, high]| (*low as f32 as f64, *high as f32 as f64))
            .unzip();
        let dt = model.ffi().opt.timestep * task.frame_skip() as f64;
        let torso_body = if task == TaskId::Ant {
            model
                .name_to_id(MjtObjBase::mjOBJ_BODY, "torso")
                .unwrap_or(1)
        } else {
            0
        };
        Env {
            task,
            data,
            init_qpos,
            init_qvel,
            action_low,
            action_high,
            dt,
            torso_body,
            rng: ChaCha8Rng::seed_from_u64(seed),
            elapsed_steps: 0,
        }
    }

    pub fn task(&self) -> TaskId {
        self.task
    }

    pub fn obs_dim(&self) -> usize {
        self.task.obs_dim()
    }

    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Lower bounds of the action box.
    pub fn action_low(&self) -> &[f64] {
        &self.action_low
    }

    /// Upper bounds of the action box.
    pub fn action_high(&self) -> &[f64] {
        &self.action_high
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Seconds of simulated time per environment step (timestep × frame skip).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The simulation's state, for a renderer to read (MuJoCo's scene update takes it
    /// mutably); stepping it directly would bypass the task.
    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Steps taken since the last reset.
    pub fn elapsed_steps(&self) -> usize {
        self.elapsed_steps
    }

    /// Restarts the noise sequence of later resets from `seed`.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Starts a new episode from the model's initial state plus the task's reset noise and
    /// writes the first observation into `obs`.
    pub fn reset(&mut self, obs: &mut [f64]) {
        self.data.reset();
        self.elapsed_steps = 0;
        let (qpos_noise, qvel_noise) = reset_noise(self.task);
        let qpos = perturb(&self.init_qpos, qpos_noise, &mut self.rng);
        let qvel = perturb(&self.init_qvel, qvel_noise, &mut self.rng);
        self.write_state(&qpos, &qvel);
        self.observe(obs);
    }

    /// Puts the simulation in the given joint state (Gymnasium's `set_state`), keeping the
    /// episode's step count. Rejects vectors of the wrong width, or with a value that is NaN
    /// or beyond MuJoCo's ±1e10 (a state inside that range may still step out of it, as any).
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), TaskError> {
        self.check_state("qpos", qpos, self.init_qpos.len())?;
        self.check_state("qvel", qvel, self.init_qvel.len())?;
        self.write_state(qpos, qvel);
        Ok(())
    }

    fn write_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// Applies `action` for one environment step and writes the next observation into `obs`.
    /// The action is used as given (MuJoCo clamps controls to their range; the control cost
    /// sees the unclamped values, as in Gymnasium).
    pub fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Step, TaskError> {
        self.check_action(action)?;
        let before = self.tracked_position();
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.task.frame_skip() {
            self.data.step();
        }
        if self.task.needs_constraint_forces() {
            self.data.rne_post_constraint();
        }
        let after = self.tracked_position();
        let x_velocity = (after - before) / self.dt;
        let square_sum: f64 = action.iter().map(|a| a * a).sum();
        self.observe(obs);

        let qpos = self.data.qpos();
        let (reward, terminated) = match self.task {
            TaskId::Hopper => {
                let healthy = qpos[2..]
                    .iter()
                    .chain(self.data.qvel())
                    .all(|&s| -100.0 < s && s < 100.0)
                    && 0.7 < qpos[1]
                    && qpos[1] < f64::INFINITY
                    && -0.2 < qpos[2]
                    && qpos[2] < 0.2;
                ((x_velocity + 1.0) - 1e-3 * square_sum, !healthy)
            }
            TaskId::Walker2d => {
                let healthy = 0.8 < qpos[1] && qpos[1] < 2.0 && -1.0 < qpos[2] && qpos[2] < 1.0;
                ((x_velocity + 1.0) - 1e-3 * square_sum, !healthy)
            }
            TaskId::Swimmer => (x_velocity - 1e-4 * square_sum, false),
            TaskId::HalfCheetah => (x_velocity - 0.1 * square_sum, false),
            TaskId::InvertedPendulum => {
                let fallen = obs.iter().any(|v| !v.is_finite()) || obs[1].abs() > 0.2;
                (1.0, fallen)
            }
            TaskId::InvertedDoublePendulum => {
                let [x, _, y] = self.data.site_xpos()[0];
                let distance_penalty = 0.01 * x * x + (y - 2.0) * (y - 2.0);
                let qvel = self.data.qvel();
                let velocity_penalty = 1e-3 * qvel[1] * qvel[1] + 5e-3 * qvel[2] * qvel[2];
                (10.0 - distance_penalty - velocity_penalty, y <= 1.0)
            }
            TaskId::Ant => {
                let healthy = qpos.iter().chain(self.data.qvel()).all(|s| s.is_finite())
                    && 0.2 <= qpos[2]
                    && qpos[2] <= 1.0;
                ((x_velocity + 1.0) - 0.5 * square_sum, !healthy)
            }
            TaskId::Humanoid => {
                let healthy = 1.0 < qpos[2] && qpos[2] < 2.0;
                let ctrl_cost = 0.1 * self.data.ctrl().iter().map(|c| c * c).sum::<f64>();
                ((1.25 * x_velocity + 5.0) - ctrl_cost, !healthy)
            }
        };
        self.elapsed_steps += 1;
        Ok(Step {
            reward,
            terminated,
            truncated: self.elapsed_steps >= MAX_EPISODE_STEPS,
        })
    }

    /// The x coordinate whose velocity the task rewards (0 for the pendulums, which reward
    /// none): the root joint for planar walkers, the torso for Ant, the centre of mass for
    /// Humanoid.
    fn tracked_position(&self) -> f64 {
        match self.task {
            TaskId::Hopper | TaskId::Walker2d | TaskId::Swimmer | TaskId::HalfCheetah => {
                self.data.qpos()[0]
            }
            TaskId::Ant => self.data.xpos()[self.torso_body][0],
            TaskId::Humanoid => {
                let masses = self.data.model().body_mass();
                let weighted: f64 = masses
                    .iter()
                    .zip(self.data.xipos())
                    .map(|(m, p)| m * p[0])
                    .sum();
                weighted / masses.iter().sum::<f64>()
            }
            TaskId::InvertedPendulum | TaskId::InvertedDoublePendulum => 0.0,
        }
    }

    /// Writes the task's observation of the current state into `obs` (`obs_dim` values).
    pub fn observe(&self, obs: &mut [f64]) {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let clip10 = |v: &f64| v.clamp(-10.0, 10.0);
        let mut out = Writer { obs, at: 0 };
        match self.task {
            TaskId::Hopper | TaskId::Walker2d => {
                out.put(&qpos[1..]);
                out.put_map(qvel, clip10);
            }
            TaskId::HalfCheetah => {
                out.put(&qpos[1..]);
                out.put(qvel);
            }
            TaskId::Swimmer | TaskId::Ant => {
                out.put(&qpos[2..]);
                out.put(qvel);
            }
            TaskId::InvertedPendulum => {
                out.put(qpos);
                out.put(qvel);
            }
            TaskId::InvertedDoublePendulum => {
                out.put(&qpos[..1]);
                out.put_map(&qpos[1..], |q| q.sin());
                out.put_map(&qpos[1..], |q| q.cos());
                out.put_map(qvel, clip10);
                out.put_map(self.data.qfrc_constraint(), clip10);
            }
            TaskId::Humanoid => {
                out.put(&qpos[2..]);
                out.put(qvel);
                out.put(self.data.cinert().as_flattened());
                out.put(self.data.cvel().as_flattened());
                out.put(self.data.qfrc_actuator());
                out.put(self.data.cfrc_ext().as_flattened());
            }
        }
        debug_assert_eq!(out.at, self.task.obs_dim());
    }

    fn check_action(&self, action: &[f64]) -> Result<(), TaskError> {
        if action.len() != self.act_dim() {
            return Err(TaskError::ActionWidth {
                task: self.task,
                expected: self.act_dim(),
                got: action.len(),
            });
        }
        match action.iter().position(|a| !a.is_finite()) {
            Some(index) => Err(TaskError::NonFiniteAction {
                task: self.task,
                index,
                value: action[index],
            }),
            None => Ok(()),
        }
    }

    fn check_state(
        &self,
        field: &'static str,
        values: &[f64],
        expected: usize,
    ) -> Result<(), TaskError> {
        if values.len() != expected {
            return Err(TaskError::StateWidth {
                task: self.task,
                field,
                expected,
                got: values.len(),
            });
        }
        // Written so that NaN fails too.
        match values
            .iter()
            .position(|v| v.is_nan() || v.abs() > MAX_STATE)
        {
            Some(index) => Err(TaskError::StateOutOfRange {
                task: self.task,
                field,
                index,
                value: values[index],
            }),
            None => Ok(()),
        }
    }
}

fn perturb(base: &[f64], noise: Noise, rng: &mut ChaCha8Rng) -> Vec<f64> {
    base.iter()
        .map(|&value| match noise {
            Noise::Uniform(scale) => value + rng.random_range(-scale..scale),
            Noise::Normal(scale) => value + scale * rng.sample::<f64, _>(StandardNormal),
        })
        .collect()
}

/// Appends slices to an observation buffer.
struct Writer<'a> {
    obs: &'a mut [f64],
    at: usize,
}

impl Writer<'_> {
    fn put(&mut self, values: &[f64]) {
        self.obs[self.at..self.at + values.len()].copy_from_slice(values);
        self.at += values.len();
    }

    fn put_map(&mut self, values: &[f64], f: impl Fn(&f64) -> f64) {
        for (slot, value) in self.obs[self.at..self.at + values.len()]
            .iter_mut()
            .zip(values)
        {
            *slot = f(value);
        }
        self.at += values.len();
    }
}
