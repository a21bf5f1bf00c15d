//! Training targets of one iteration (PPN/PTN use them exactly as PPO computes them, plus the
//! look-ahead of §3.1): GAE advantages, bootstrapped returns, and for each sample `t` which
//! depth-i terms exist.
//!
//! Data is step-major: sample `k = t·num_envs + e` is step `t` of environment `e`, so the same
//! environment's next step is `k + num_envs`.

/// One iteration's per-step data that the targets are computed from (all of length n).
#[derive(Clone, Copy)]
pub struct Steps<'a> {
    pub rewards: &'a [f32],
    pub values: &'a [f32],
    pub next_values: &'a [f32],
    pub terminated: &'a [bool],
    pub truncated: &'a [bool],
    pub num_envs: usize,
}

/// Generalised advantage estimates and returns.
///
/// `next_values[k]` is the value of the state step `k` led to: the next sample's value inside
/// the data, the kept final observation's value when the time limit truncated the episode, the
/// value of the observation after the last step for the last sample of each environment. A
/// terminated step bootstraps nothing; any episode end (terminated or truncated) cuts the GAE
/// chain.
pub fn gae(steps: &Steps, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let Steps {
        rewards,
        values,
        next_values,
        terminated,
        truncated,
        num_envs,
    } = *steps;
    let n = rewards.len();
    let mut advantages = vec![0.0f32; n];
    for k in (0..n).rev() {
        let bootstrap = if terminated[k] {
            0.0
        } else {
            gamma * next_values[k]
        };
        let delta = rewards[k] + bootstrap - values[k];
        let continues = !(terminated[k] || truncated[k]) && k + num_envs < n;
        let later = if continues {
            advantages[k + num_envs]
        } else {
            0.0
        };
        advantages[k] = delta + gamma * lambda * later;
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

/// `masks[i][k]`: whether sample `k` has a depth-`i` term, for `i` in `0..=depth` — that is,
/// step `t + i` lies inside the data and no episode ended at `t … t+i−1`.
pub fn lookahead_masks(
    terminated: &[bool],
    truncated: &[bool],
    num_envs: usize,
    depth: usize,
) -> Vec<Vec<bool>> {
    let n = terminated.len();
    let mut masks = vec![vec![true; n]];
    for i in 1..=depth {
        let previous = &masks[i - 1];
        let mask = (0..n)
            .map(|k| {
                let last = k + (i - 1) * num_envs; // step t+i−1 of the same environment
                previous[k] && k + i * num_envs < n && !(terminated[last] || truncated[last])
            })
            .collect();
        masks.push(mask);
    }
    masks
}

/// Index of sample `k`'s depth-`i` target, clamped into the data where the term is masked.
pub fn shifted_index(k: usize, n: usize, num_envs: usize, i: usize) -> usize {
    (k + i * num_envs).min(n - 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    // One environment, five steps: terminated at t=1, truncated at t=3.
    const REWARDS: [f32; 5] = [1.0, 2.0, 3.0, 4.0, 5.0];
    const VALUES: [f32; 5] = [0.5, 0.4, 0.3, 0.2, 0.1];
    // t0 → v(t1); t1 terminated (unused); t2 → v(t3); t3 truncated → v(final obs) = 0.7;
    // t4 is the last step → v(obs after it) = 0.6.
    const NEXT: [f32; 5] = [0.4, 123.0, 0.2, 0.7, 0.6];
    const TERMINATED: [bool; 5] = [false, true, false, false, false];
    const TRUNCATED: [bool; 5] = [false, false, false, true, false];

    fn alone() -> Steps<'static> {
        Steps {
            rewards: &REWARDS,
            values: &VALUES,
            next_values: &NEXT,
            terminated: &TERMINATED,
            truncated: &TRUNCATED,
            num_envs: 1,
        }
    }

    #[test]
    fn gae_and_returns_by_hand() {
        let (adv, ret) = gae(&alone(), 0.9, 0.8);
        // δ = [1+.9·.4−.5, 2−.4, 3+.9·.2−.3, 4+.9·.7−.2, 5+.9·.6−.1] = [.86, 1.6, 2.88, 4.43, 5.44]
        // A4 = 5.44; A3 = 4.43 (episode end); A2 = 2.88 + .72·4.43; A1 = 1.6; A0 = .86 + .72·1.6
        let expected = [0.86 + 0.72 * 1.6, 1.6, 2.88 + 0.72 * 4.43, 4.43, 5.44];
        assert!(close(&adv, &expected), "{adv:?}");
        let expected_ret: Vec<f32> = expected.iter().zip(VALUES).map(|(a, v)| a + v).collect();
        assert!(close(&ret, &expected_ret), "{ret:?}");
    }

    #[test]
    fn interleaved_environments_give_the_same_targets() {
        // Environment 0 is the sequence above, environment 1 a constant one; step-major layout.
        let mut r = vec![];
        let (mut v, mut nv, mut te, mut tr) = (vec![], vec![], vec![], vec![]);
        for t in 0..5 {
            r.extend([REWARDS[t], 1.0]);
            v.extend([VALUES[t], 0.0]);
            nv.extend([NEXT[t], 0.0]);
            te.extend([TERMINATED[t], false]);
            tr.extend([TRUNCATED[t], false]);
        }
        let steps = Steps {
            rewards: &r,
            values: &v,
            next_values: &nv,
            terminated: &te,
            truncated: &tr,
            num_envs: 2,
        };
        let (adv, _) = gae(&steps, 0.9, 0.8);
        let (alone, _) = gae(&alone(), 0.9, 0.8);
        let env0: Vec<f32> = adv.iter().step_by(2).copied().collect();
        assert!(close(&env0, &alone), "{env0:?} vs {alone:?}");
        // Environment 1: δ = 1 everywhere, A_t = Σ (.72)^j over the remaining steps.
        let env1: Vec<f32> = adv.iter().skip(1).step_by(2).copied().collect();
        let expected: Vec<f32> = (0..5)
            .map(|t| (0..5 - t).map(|j| 0.72f32.powi(j)).sum())
            .collect();
        assert!(close(&env1, &expected), "{env1:?}");
    }

    #[test]
    fn lookahead_masks_stop_at_episode_ends_and_the_data_end() {
        let masks = lookahead_masks(&TERMINATED, &TRUNCATED, 1, 2);
        assert_eq!(masks[0], vec![true; 5]);
        // depth 1 needs no end at t and t+1 inside: t0 yes, t1 ended, t2 yes, t3 ended, t4 outside.
        assert_eq!(masks[1], vec![true, false, true, false, false]);
        // depth 2 also needs no end at t+1: t0 (end at 1), t2 (end at 3) are masked too.
        assert_eq!(masks[2], vec![false; 5]);

        let long = lookahead_masks(
            &[false; 6],
            &[false, false, false, true, false, false],
            1,
            2,
        );
        assert_eq!(long[2], vec![true, true, false, false, false, false]);
    }

    #[test]
    fn shifted_indices_follow_the_same_environment() {
        let shifted = |i| {
            (0..6)
                .map(|k| shifted_index(k, 6, 2, i))
                .collect::<Vec<_>>()
        };
        assert_eq!(shifted(1), vec![2, 3, 4, 5, 5, 5]);
        assert_eq!(shifted(0), vec![0, 1, 2, 3, 4, 5]);
    }
}
