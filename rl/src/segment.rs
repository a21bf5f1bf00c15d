//! What a collector hands the learner: `steps` steps of `num_envs` environments under one
//! weights version, step-major (`k = t·num_envs + e`), and the statistics the learner folds
//! into the normalisers it publishes with the next weights.

use ptn_tasks::Episode;

use crate::normalize::RunningMeanStd;

#[derive(Clone, Debug)]
pub struct Segment {
    /// The weights version whose policy produced the actions.
    pub weights_version: u64,
    pub num_envs: usize,
    pub steps: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[steps·num_envs, obs_dim]` observations, normalised with the weights' statistics.
    pub obs: Vec<f32>,
    /// `[steps·num_envs, act_dim]` sampled actions, before clipping to the box.
    pub actions: Vec<f32>,
    /// Behaviour log-probabilities of those actions.
    pub log_probs: Vec<f32>,
    /// Rewards, scaled with the weights' return statistics.
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Normalised final observations of time-limit truncations: (sample, observation).
    pub truncated_obs: Vec<(usize, Vec<f32>)>,
    /// `[num_envs, obs_dim]` normalised observations after the last step.
    pub last_obs: Vec<f32>,
    /// Statistics of the raw observations acted on, and of the discounted returns.
    pub obs_stats: RunningMeanStd,
    pub return_stats: RunningMeanStd,
    /// Episodes that finished, with the segment step they finished at.
    pub episodes: Vec<(usize, Episode)>,
}

impl Segment {
    pub fn samples(&self) -> usize {
        self.steps * self.num_envs
    }
}

/// Segments of equal length side by side: the environments of every segment become columns
/// of one step-major batch, so targets never chain across segments.
pub struct Joined {
    pub num_envs: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub truncated_obs: Vec<(usize, Vec<f32>)>,
    pub last_obs: Vec<f32>,
}

/// Joins segments of the same length and widths (the caller checks that).
pub fn join(segments: &[Segment]) -> Joined {
    let steps = segments[0].steps;
    let (obs_dim, act_dim) = (segments[0].obs_dim, segments[0].act_dim);
    let num_envs: usize = segments.iter().map(|s| s.num_envs).sum();
    let n = steps * num_envs;
    let mut j = Joined {
        num_envs,
        obs: Vec::with_capacity(n * obs_dim),
        actions: Vec::with_capacity(n * act_dim),
        log_probs: Vec::with_capacity(n),
        rewards: Vec::with_capacity(n),
        terminated: Vec::with_capacity(n),
        truncated: Vec::with_capacity(n),
        truncated_obs: Vec::new(),
        last_obs: Vec::with_capacity(num_envs * obs_dim),
    };
    for t in 0..steps {
        for s in segments {
            let rows = t * s.num_envs..(t + 1) * s.num_envs;
            j.obs
                .extend_from_slice(&s.obs[rows.start * obs_dim..rows.end * obs_dim]);
            j.actions
                .extend_from_slice(&s.actions[rows.start * act_dim..rows.end * act_dim]);
            j.log_probs.extend_from_slice(&s.log_probs[rows.clone()]);
            j.rewards.extend_from_slice(&s.rewards[rows.clone()]);
            j.terminated.extend_from_slice(&s.terminated[rows.clone()]);
            j.truncated.extend_from_slice(&s.truncated[rows]);
        }
    }
    let mut offset = 0;
    for s in segments {
        for (k, o) in &s.truncated_obs {
            let (t, e) = (k / s.num_envs, k % s.num_envs);
            j.truncated_obs.push((t * num_envs + offset + e, o.clone()));
        }
        j.last_obs.extend_from_slice(&s.last_obs);
        offset += s.num_envs;
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    fn segment(num_envs: usize, tag: f32) -> Segment {
        let steps = 2;
        let n = steps * num_envs;
        Segment {
            weights_version: 1,
            num_envs,
            steps,
            obs_dim: 1,
            act_dim: 1,
            obs: (0..n).map(|k| tag + k as f32).collect(),
            actions: vec![0.0; n],
            log_probs: vec![0.0; n],
            rewards: (0..n).map(|k| tag + k as f32).collect(),
            terminated: vec![false; n],
            truncated: (0..n).map(|k| k == n - 1).collect(),
            truncated_obs: vec![(n - 1, vec![tag + 100.0])],
            last_obs: (0..num_envs).map(|e| tag + 50.0 + e as f32).collect(),
            obs_stats: RunningMeanStd::new(1),
            return_stats: RunningMeanStd::new(1),
            episodes: vec![],
        }
    }

    #[test]
    fn joined_segments_become_columns_of_one_batch() {
        // Segment A: 1 env (samples a0, a1); B: 2 envs (b0 b1 | b2 b3), steps 2.
        let j = join(&[segment(1, 0.0), segment(2, 10.0)]);
        assert_eq!(j.num_envs, 3);
        // Step-major: t=0 → a0, b0, b1; t=1 → a1, b2, b3.
        assert_eq!(j.rewards, vec![0.0, 10.0, 11.0, 1.0, 12.0, 13.0]);
        // A's truncation at its sample 1 (t=1, e=0) is joined sample 3; B's at sample 3
        // (t=1, e=1) is joined sample 1·3 + 1 + 1 = 5.
        assert_eq!(j.truncated_obs, vec![(3, vec![100.0]), (5, vec![110.0])]);
        assert_eq!(j.truncated, vec![false, false, false, true, false, true]);
        assert_eq!(j.last_obs, vec![50.0, 60.0, 61.0]);
    }
}
