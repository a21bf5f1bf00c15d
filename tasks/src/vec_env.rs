//! N environments of one task stepped together, with auto-reset.
//!
//! When an episode ends, the environment is reset in the same step and the observation it
//! ended on is kept in [`VecEnv::final_obs`]: a learner needs it to bootstrap the value of an
//! episode cut by the time limit. Environment `i` is seeded with `seed + i`, as Gymnasium's
//! vector environments do.

use crate::env::{Assets, Env, TaskError};
use crate::task::TaskId;

/// A finished episode's statistics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Episode {
    /// Which environment of the vector ran it.
    pub env: usize,
    /// Undiscounted sum of rewards.
    pub total_reward: f64,
    pub length: usize,
    /// Ended by the time limit rather than by a terminal state.
    pub truncated: bool,
}

pub struct VecEnv {
    task: TaskId,
    envs: Vec<Env>,
    obs: Vec<f64>,
    final_obs: Vec<f64>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    running_reward: Vec<f64>,
    finished: Vec<Episode>,
}

impl VecEnv {
    /// `num_envs` environments of `task` sharing one loaded model, all reset.
    pub fn new(
        task: TaskId,
        num_envs: usize,
        seed: u64,
        assets: &Assets,
    ) -> Result<VecEnv, TaskError> {
        let model = assets.load(task)?;
        let envs: Vec<Env> = (0..num_envs as u64)
            .map(|i| Env::new(task, model.clone(), seed.wrapping_add(i)))
            .collect();
        let width = num_envs * task.obs_dim();
        let mut vec_env = VecEnv {
            task,
            envs,
            obs: vec![0.0; width],
            final_obs: vec![0.0; width],
            rewards: vec![0.0; num_envs],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
            running_reward: vec![0.0; num_envs],
            finished: Vec::new(),
        };
        vec_env.reset();
        Ok(vec_env)
    }

    pub fn task(&self) -> TaskId {
        self.task
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    pub fn obs_dim(&self) -> usize {
        self.task.obs_dim()
    }

    pub fn act_dim(&self) -> usize {
        self.envs[0].act_dim()
    }

    /// The action box (the same for every environment).
    pub fn action_bounds(&self) -> (&[f64], &[f64]) {
        (self.envs[0].action_low(), self.envs[0].action_high())
    }

    /// Starts a new episode in every environment; running episodes are dropped unrecorded.
    pub fn reset(&mut self) {
        let dim = self.obs_dim();
        for (env, obs) in self.envs.iter_mut().zip(self.obs.chunks_exact_mut(dim)) {
            env.reset(obs);
        }
        self.running_reward.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
    }

    /// Steps every environment with its row of `actions` (`num_envs × act_dim`, row-major).
    /// The whole batch is checked first, so a bad action leaves every environment untouched.
    pub fn step(&mut self, actions: &[f64]) -> Result<(), TaskError> {
        let act_dim = self.act_dim();
        if actions.len() != self.num_envs() * act_dim {
            return Err(TaskError::ActionWidth {
                task: self.task,
                expected: self.num_envs() * act_dim,
                got: actions.len(),
            });
        }
        if let Some(index) = actions.iter().position(|a| !a.is_finite()) {
            return Err(TaskError::NonFiniteAction {
                task: self.task,
                index,
                value: actions[index],
            });
        }
        let dim = self.obs_dim();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let obs = &mut self.obs[i * dim..(i + 1) * dim];
            let step = env.step(&actions[i * act_dim..(i + 1) * act_dim], obs)?;
            self.rewards[i] = step.reward;
            self.terminated[i] = step.terminated;
            self.truncated[i] = step.truncated;
            self.running_reward[i] += step.reward;
            if step.terminated || step.truncated {
                self.finished.push(Episode {
                    env: i,
                    total_reward: self.running_reward[i],
                    length: env.elapsed_steps(),
                    truncated: !step.terminated,
                });
                self.running_reward[i] = 0.0;
                self.final_obs[i * dim..(i + 1) * dim].copy_from_slice(obs);
                env.reset(obs);
            }
        }
        Ok(())
    }

    /// Observations to act on next (`num_envs × obs_dim`): after an episode ended, the first
    /// observation of the next one.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// The observation environment `i` ended its episode on in the last step, if it did.
    pub fn final_obs(&self, i: usize) -> Option<&[f64]> {
        let dim = self.obs_dim();
        (self.terminated[i] || self.truncated[i]).then(|| &self.final_obs[i * dim..(i + 1) * dim])
    }

    /// Episodes finished since the last call.
    pub fn take_episodes(&mut self) -> Vec<Episode> {
        std::mem::take(&mut self.finished)
    }

    /// The environments, for inspection.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assets() -> Assets {
        Assets::locate().expect("model files must be set up (deploy/setup.sh)")
    }

    #[test]
    fn termination_resets_and_keeps_the_final_observation() {
        // Pushing the cart hard one way drops the pole within a few dozen steps.
        let mut envs = VecEnv::new(TaskId::InvertedPendulum, 2, 7, &assets()).unwrap();
        let mut steps = 0;
        loop {
            envs.step(&[3.0, 0.0]).unwrap();
            steps += 1;
            if envs.terminated()[0] {
                break;
            }
            assert!(
                envs.final_obs(0).is_none(),
                "no final observation while the episode runs"
            );
            assert!(steps < 200, "pole never fell");
        }
        assert!(!envs.truncated()[0]);
        let final_obs = envs.final_obs(0).unwrap();
        assert!(
            final_obs[1].abs() > 0.2,
            "final observation is the fallen state: {final_obs:?}"
        );
        let next = &envs.obs()[..4];
        assert!(
            next[1].abs() <= 0.01 && next[0].abs() <= 0.01,
            "reset state expected: {next:?}"
        );
        assert_eq!(envs.envs()[0].elapsed_steps(), 0);
        assert_eq!(envs.rewards()[0], 1.0);

        let episodes = envs.take_episodes();
        let first = episodes.iter().find(|e| e.env == 0).unwrap();
        assert_eq!(first.length, steps);
        assert_eq!(first.total_reward, steps as f64);
        assert!(!first.truncated);
        assert!(
            envs.take_episodes().is_empty(),
            "episodes are handed out once"
        );
    }

    #[test]
    fn time_limit_truncates_without_terminating() {
        // Swimmer never terminates, so every episode ends at the time limit.
        let mut envs = VecEnv::new(TaskId::Swimmer, 1, 3, &assets()).unwrap();
        let action = [0.5, -0.5];
        for step in 1..=999 {
            envs.step(&action).unwrap();
            assert!(
                !envs.truncated()[0] && !envs.terminated()[0],
                "ended early at {step}"
            );
        }
        let before_last = envs.obs().to_vec();
        envs.step(&action).unwrap();
        assert!(envs.truncated()[0] && !envs.terminated()[0]);
        let final_obs = envs.final_obs(0).unwrap().to_vec();
        assert_ne!(
            final_obs, before_last,
            "the final observation is the state after step 1000"
        );
        assert_ne!(final_obs, envs.obs(), "the environment was reset");
        let episodes = envs.take_episodes();
        assert_eq!(episodes.len(), 1);
        assert_eq!(episodes[0].length, 1000);
        assert!(episodes[0].truncated);
        // The next episode runs its own 1000 steps.
        envs.step(&action).unwrap();
        assert!(envs.final_obs(0).is_none());
        assert_eq!(envs.envs()[0].elapsed_steps(), 1);
    }

    #[test]
    fn bad_actions_are_rejected_before_any_environment_steps() {
        let mut envs = VecEnv::new(TaskId::Hopper, 3, 0, &assets()).unwrap();
        let obs = envs.obs().to_vec();
        let err = envs.step(&[0.0; 8]).unwrap_err().to_string();
        assert!(err.contains("9") && err.contains("8"), "{err}");
        let mut actions = [0.1; 9];
        actions[7] = f64::NAN;
        let err = envs.step(&actions).unwrap_err().to_string();
        assert!(err.contains("value 7") && err.contains("NaN"), "{err}");
        assert_eq!(envs.obs(), obs.as_slice());
        assert!(envs.envs().iter().all(|env| env.elapsed_steps() == 0));
    }

    #[test]
    fn declared_widths_match_the_models() {
        for task in TaskId::ALL {
            let env = Env::open(task, &assets(), 0).unwrap();
            let mut obs = vec![0.0; task.obs_dim()];
            let mut env = env;
            env.reset(&mut obs);
            assert_eq!(env.act_dim(), task.act_dim(), "{task}");
        }
    }

    #[test]
    fn environments_are_seeded_apart_and_reproducibly() {
        let a = VecEnv::new(TaskId::HalfCheetah, 2, 11, &assets()).unwrap();
        let b = VecEnv::new(TaskId::HalfCheetah, 2, 11, &assets()).unwrap();
        let c = VecEnv::new(TaskId::HalfCheetah, 1, 12, &assets()).unwrap();
        assert_eq!(a.obs(), b.obs(), "same seed, same start");
        let dim = a.obs_dim();
        assert_ne!(a.obs()[..dim], a.obs()[dim..], "environments start apart");
        assert_eq!(
            a.obs()[dim..],
            c.obs()[..],
            "environment 1 of seed 11 is seeded 12"
        );
    }
}
