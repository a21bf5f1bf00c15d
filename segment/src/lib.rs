//! What a collector hands the learner: `steps` steps of `num_envs` environments under one
//! weights version, step-major (`k = t·num_envs + e`), and the statistics the learner folds
//! into the normalisers it publishes with the next weights.

use std::ops::{Deref, Range};
use std::sync::Arc;

use ptn_tasks::Episode;

pub mod normalize;

use crate::normalize::RunningMeanStd;

/// The most environments one collector steps (an actor, or the single-process trainer's):
/// the learner refuses actors registering more, and a run asking one process for more is
/// told to spread them over actors.
pub const MAX_COLLECTOR_ENVS: usize = 4096;

/// Bytes kept somewhere else that a segment may read in place: a shared-memory sample the
/// learner received and checked, held (and so not reused by its sender) while any view of it
/// lives.
///
/// # Safety
/// `bytes` returns the same bytes at the same address on every call, unchanged, for as long
/// as the value lives.
pub unsafe trait Backing: Send + Sync {
    fn bytes(&self) -> &[u8];
}

// SAFETY: behind the `Arc` that views hold, the vector can be neither changed nor moved.
unsafe impl Backing for Vec<u8> {
    fn bytes(&self) -> &[u8] {
        self
    }
}

/// One of a segment's f32 arrays: its own, or a view into a [`Backing`] that it keeps alive,
/// so a segment received in shared memory is copied once, into the learner's batch.
#[derive(Clone)]
pub struct Floats(Repr);

#[derive(Clone)]
enum Repr {
    Owned(Vec<f32>),
    View {
        backing: Arc<dyn Backing>,
        at: usize,
        len: usize,
    },
}

impl Floats {
    /// `len` f32s at byte `at` of `backing`, read in place; None where they cannot be (out
    /// of range, not 4-byte aligned, or a big-endian machine, where the little-endian bytes
    /// are not this machine's floats).
    pub fn view(backing: &Arc<dyn Backing>, at: usize, len: usize) -> Option<Floats> {
        let end = at.checked_add(len.checked_mul(4)?)?;
        let bytes = backing.bytes().get(at..end)?;
        (cfg!(target_endian = "little") && bytes.as_ptr().cast::<f32>().is_aligned()).then(|| {
            Floats(Repr::View {
                backing: backing.clone(),
                at,
                len,
            })
        })
    }

    /// Whether the values are read in place from a [`Backing`].
    pub fn is_view(&self) -> bool {
        matches!(self.0, Repr::View { .. })
    }
}

impl Deref for Floats {
    type Target = [f32];

    fn deref(&self) -> &[f32] {
        match &self.0 {
            Repr::Owned(values) => values,
            Repr::View { backing, at, len } => {
                let bytes = &backing.bytes()[*at..*at + 4 * len];
                // SAFETY: `view` checked the range and the alignment, every bit pattern is
                // an f32, and the backing's bytes stay put and unchanged while it lives.
                unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast(), *len) }
            }
        }
    }
}

impl From<Vec<f32>> for Floats {
    fn from(values: Vec<f32>) -> Floats {
        Floats(Repr::Owned(values))
    }
}

impl PartialEq for Floats {
    fn eq(&self, other: &Floats) -> bool {
        **self == **other
    }
}

impl std::fmt::Debug for Floats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        (**self).fmt(f)
    }
}

#[derive(Clone, Debug)]
pub struct Segment {
    /// The weights version whose policy produced the actions.
    pub weights_version: u64,
    pub num_envs: usize,
    pub steps: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[steps·num_envs, obs_dim]` observations, normalised with the weights' statistics.
    pub obs: Floats,
    /// `[steps·num_envs, act_dim]` sampled actions, before clipping to the box.
    pub actions: Floats,
    /// Behaviour log-probabilities of those actions.
    pub log_probs: Floats,
    /// Rewards, scaled with the weights' return statistics.
    pub rewards: Floats,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Normalised final observations of time-limit truncations: (sample, observation).
    pub truncated_obs: Vec<(usize, Vec<f32>)>,
    /// `[num_envs, obs_dim]` normalised observations after the last step.
    pub last_obs: Floats,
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

    /// The columns of environments `envs` alone, so that an iteration can take exactly the
    /// steps it learns from. The statistics go with the part that starts at environment 0
    /// (the others' count is 0), so that parts of one segment fold them in once.
    pub fn envs(&self, envs: Range<usize>) -> Segment {
        assert!(
            envs.start < envs.end && envs.end <= self.num_envs,
            "environments inside the segment"
        );
        let width = envs.len();
        let stats = |s: &RunningMeanStd| match envs.start {
            0 => s.clone(),
            _ => RunningMeanStd {
                count: 0.0,
                ..RunningMeanStd::new(s.dim())
            },
        };
        Segment {
            weights_version: self.weights_version,
            num_envs: width,
            steps: self.steps,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            obs: self.columns(&self.obs, self.obs_dim, &envs).into(),
            actions: self.columns(&self.actions, self.act_dim, &envs).into(),
            log_probs: self.columns(&self.log_probs, 1, &envs).into(),
            rewards: self.columns(&self.rewards, 1, &envs).into(),
            terminated: self.columns(&self.terminated, 1, &envs),
            truncated: self.columns(&self.truncated, 1, &envs),
            truncated_obs: self
                .truncated_obs
                .iter()
                .filter_map(|(k, o)| {
                    let (t, e) = (k / self.num_envs, k % self.num_envs);
                    envs.contains(&e)
                        .then(|| (t * width + e - envs.start, o.clone()))
                })
                .collect(),
            last_obs: self.last_obs[envs.start * self.obs_dim..envs.end * self.obs_dim]
                .to_vec()
                .into(),
            obs_stats: stats(&self.obs_stats),
            return_stats: stats(&self.return_stats),
            episodes: self
                .episodes
                .iter()
                .filter(|(_, e)| envs.contains(&e.env))
                .map(|&(t, e)| {
                    let env = e.env - envs.start;
                    (t, Episode { env, ..e })
                })
                .collect(),
        }
    }

    /// Of a step-major array of `width` values a sample, the samples of environments `envs`.
    fn columns<T: Copy>(&self, values: &[T], width: usize, envs: &Range<usize>) -> Vec<T> {
        (0..self.steps)
            .flat_map(|t| {
                let row = t * self.num_envs;
                values[(row + envs.start) * width..(row + envs.end) * width]
                    .iter()
                    .copied()
            })
            .collect()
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
            obs: (0..n).map(|k| tag + k as f32).collect::<Vec<_>>().into(),
            actions: vec![0.0; n].into(),
            log_probs: vec![0.0; n].into(),
            rewards: (0..n).map(|k| tag + k as f32).collect::<Vec<_>>().into(),
            terminated: vec![false; n],
            truncated: (0..n).map(|k| k == n - 1).collect(),
            truncated_obs: vec![(n - 1, vec![tag + 100.0])],
            last_obs: (0..num_envs)
                .map(|e| tag + 50.0 + e as f32)
                .collect::<Vec<_>>()
                .into(),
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

    #[test]
    fn a_split_keeps_each_environment_whole_on_its_side() {
        // 3 envs, steps 2: samples k = t·3 + e hold k; env 2 is truncated at t = 1.
        let mut s = segment(3, 0.0);
        s.obs_stats.count = 6.0;
        let episode = |env| Episode {
            env,
            total_reward: env as f64,
            length: 2,
            truncated: env == 2,
        };
        s.episodes = vec![(1, episode(0)), (1, episode(2))];
        let (head, rest) = (s.envs(0..1), s.envs(1..3));
        assert_eq!((head.num_envs, rest.num_envs), (1, 2));
        assert_eq!(*head.rewards, [0.0, 3.0]);
        assert_eq!(*rest.rewards, [1.0, 2.0, 4.0, 5.0]);
        assert_eq!(*rest.obs, [1.0, 2.0, 4.0, 5.0]);
        assert_eq!(rest.truncated, vec![false, false, false, true]);
        assert_eq!(head.truncated_obs, vec![]);
        assert_eq!(rest.truncated_obs, vec![(3, vec![100.0])]);
        assert_eq!(*head.last_obs, [50.0]);
        assert_eq!(*rest.last_obs, [51.0, 52.0]);
        assert_eq!(head.episodes, vec![(1, episode(0))]);
        assert_eq!(
            rest.episodes,
            vec![(
                1,
                Episode {
                    env: 1,
                    ..episode(2)
                }
            )]
        );
        // The statistics are folded in once: with the first part.
        assert_eq!((head.obs_stats.count, rest.obs_stats.count), (6.0, 0.0));
        assert_eq!(rest.return_stats.count, 0.0);
    }
}
