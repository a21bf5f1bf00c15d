//! The eight MuJoCo tasks of the benchmark, each matching Gymnasium's `*-v4` environment
//! (observations, rewards, termination apart from the 1000-step time limit, reset noise,
//! frame skip) on Gymnasium's own model files, and a vectorised runner with auto-reset.

mod env;
mod task;
mod vec_env;

pub use env::{Assets, Env, Step, TaskError, unstable_resets};
pub use task::{MAX_EPISODE_STEPS, TaskId, UnknownTask};
pub use vec_env::{Episode, VecEnv};
