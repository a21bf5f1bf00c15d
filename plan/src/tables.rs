//! The paper's planning experiments on a trained model.
//!
//! * Table 1 (§4.2): the correlation between π(a|s) and Q⁰(s, a) with d = 1, i.e.
//!   `Q⁰ = r̂(ŝ, a) + γ·v̂(f_tr(ŝ, a))`, over uniformly sampled actions at each state of a
//!   trajectory collected with the model-free policy; reported as the mean and variance of the
//!   per-state correlations. The paper does not say whether it correlates the density π, log π
//!   or ranks, nor whether its Q⁰ is Eq. 5's or π-Q-backup's Eq. 7, so all four readings are
//!   computed, and a control: π against √π, what the π-Q reading gives with Q⁰ held level.
//! * Table 2 (§4.3): returns of π-Q-backup and Q-backup for several b at d = 2, λ = 0.95.

use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, ensure};
use ptn_tasks::{Assets, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Tensor};

use crate::agent::{Agent, TestPolicy, mean_std};
use crate::planner::{Backup, TreeParams, pi_q_values};
use ptn_model::networks::gaussian_log_prob;

/// One reading of Table 1: the mean and variance over states of the per-state correlation.
#[derive(Clone, Copy, Debug)]
pub struct Reading {
    pub mean: f64,
    pub variance: f64,
}

/// Table 1's numbers for one model, in each reading of "the correlation of π and Q".
pub struct Correlation {
    pub states: usize,
    pub actions_per_state: usize,
    /// Pearson's r of the density π(a|s) with Q⁰: the paper's words taken literally.
    pub density: Reading,
    /// Pearson's r of log π(a|s) with Q⁰.
    pub log_density: Reading,
    /// Spearman's ρ of π with Q⁰ (log π ranks alike).
    pub ranks: Reading,
    /// Pearson's r of π with π-Q-backup's Q⁰ = √((Q⁰ + shift)·π) (Eq. 7, the shift of its
    /// footnote taken over the state's actions, as the planner takes it over a node's
    /// branches), which holds π itself.
    pub backed_up: Reading,
    /// Pearson's r of π with √π: π-Q's reading where Q⁰ does not vary across the actions, so
    /// what π alone brings to it.
    pub control: Reading,
}

/// Pearson correlation of two equally long samples (NaN when either is constant).
pub fn pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    sxy / (sxx * syy).sqrt()
}

/// Spearman's rank correlation: Pearson's r of the ranks, ties sharing their mean rank.
pub fn spearman(x: &[f64], y: &[f64]) -> f64 {
    pearson(&ranks(x), &ranks(y))
}

/// The rank of each value (0-based), ties given the mean of the ranks they span.
fn ranks(x: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut ranks = vec![0.0; x.len()];
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && x[order[end]] == x[order[start]] {
            end += 1;
        }
        let shared = (start + end - 1) as f64 / 2.0;
        for &i in &order[start..end] {
            ranks[i] = shared;
        }
        start = end;
    }
    ranks
}

/// Each reading's mean and variance over the states' correlations.
fn reading(correlations: &[f64]) -> Reading {
    let (mean, std) = mean_std(correlations);
    Reading {
        mean,
        variance: std * std,
    }
}

/// Bounds of Table 1's sizes, a hundred times the paper's each: beyond them the states'
/// readings and one state's batch of actions outgrow memory (a `--steps` of 10⁹ asked for
/// 40 GB at once).
const MOST_STATES: usize = 1_000_000;
const MOST_ACTIONS: usize = 10_000;

/// Collects `steps` states with the model-free policy (sampling, as during training) and, at
/// each, correlates π(a|s) with Q⁰(s, a) over `actions` actions drawn uniformly from the box.
pub fn correlation(agent: &Agent, steps: usize, actions: usize, seed: u64) -> Result<Correlation> {
    ensure!(steps >= 1, "Table 1 needs at least one state, got {steps}");
    ensure!(
        steps <= MOST_STATES,
        "Table 1 takes at most {MOST_STATES} states (the paper's is 10 000), got {steps}"
    );
    ensure!(
        actions >= 2,
        "Table 1 needs at least 2 actions per state to correlate over, got {actions}"
    );
    ensure!(
        actions <= MOST_ACTIONS,
        "Table 1 takes at most {MOST_ACTIONS} actions per state (the paper's is 100), got {actions}"
    );
    let net = agent
        .tree_net()
        .context("Table 1 needs a PTN or PPN model (it uses the transition model)")?;
    let gamma = agent.cfg.gamma;
    let assets = Assets::locate()?;
    let mut envs = VecEnv::new(agent.cfg.env, 8, seed, &assets)?;
    let (low, high) = envs.action_bounds();
    let (low, high) = (low.to_vec(), high.to_vec());
    let act_dim = low.len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xc0de);
    let delta = TreeParams::paper(gamma).delta as f32;
    // Per state: Pearson on π, Pearson on log π, Spearman, Pearson on π with π-Q's Q⁰, and
    // with √π.
    let mut correlations: Vec<[f64; 5]> = Vec::with_capacity(steps);
    let mut clipped = vec![0.0f64; envs.num_envs() * act_dim];
    // States where π or Q⁰ is level over the sampled actions have no correlation; a model
    // that gives nothing else must end with an error, not loop for ever.
    let most_visits = 10 * steps + 1_000;
    let mut visited = 0;
    while correlations.len() < steps {
        ensure!(
            visited < most_visits,
            "only {} of {visited} states gave a finite correlation (π or Q⁰ level over the \
             sampled actions); the model may be degenerate",
            correlations.len()
        );
        visited += envs.num_envs();
        let obs = envs.obs().to_vec();
        let rows = envs.num_envs();
        // The uniform actions of every state of this step, as one batch.
        let uniform: Vec<f32> = (0..rows * actions)
            .flat_map(|_| {
                low.iter()
                    .zip(&high)
                    .map(|(lo, hi)| rng.random_range(*lo..=*hi) as f32)
                    .collect::<Vec<_>>()
            })
            .collect();
        let (q, log_pi) = tch::no_grad(|| {
            let state = net.encode(&agent.normalize(&obs));
            let latent = state.size()[1];
            let state = state
                .unsqueeze(1)
                .expand([rows as i64, actions as i64, latent], false)
                .reshape([-1, latent]);
            let a = Tensor::from_slice(&uniform).view([-1, act_dim as i64]);
            let q = net.reward(&state, &a) + net.value(&net.transition(&state, &a)) * gamma;
            let log_pi = gaussian_log_prob(&a, &net.policy_mean(&state), net.log_std());
            let to_vec =
                |t: Tensor| Vec::<f32>::try_from(t.to_kind(Kind::Float)).expect("converts");
            (to_vec(q), to_vec(log_pi))
        });
        for r in 0..rows {
            let span = r * actions..(r + 1) * actions;
            let mut backed_up = q[span.clone()].to_vec();
            pi_q_values(&mut backed_up, &log_pi[span.clone()], delta);
            let widen = |v: &[f32]| v.iter().map(|&v| v as f64).collect::<Vec<_>>();
            let (q, log_pi, backed_up) = (
                widen(&q[span.clone()]),
                widen(&log_pi[span]),
                widen(&backed_up),
            );
            let pi: Vec<f64> = log_pi.iter().map(|v| v.exp()).collect();
            let c = [
                pearson(&pi, &q),
                pearson(&log_pi, &q),
                spearman(&pi, &q),
                pearson(&pi, &backed_up),
                pearson(&pi, &pi.iter().map(|p| p.sqrt()).collect::<Vec<_>>()),
            ];
            if c.iter().all(|c| c.is_finite()) && correlations.len() < steps {
                correlations.push(c);
            }
        }
        let acted = agent.act(&obs, &TestPolicy::Sample, &mut rng)?;
        for (i, a) in acted.actions.iter().enumerate() {
            clipped[i] = (*a as f64).clamp(low[i % act_dim], high[i % act_dim]);
        }
        envs.step(&clipped)?;
    }
    let of = |k: usize| reading(&correlations.iter().map(|c| c[k]).collect::<Vec<_>>());
    Ok(Correlation {
        states: correlations.len(),
        actions_per_state: actions,
        density: of(0),
        log_density: of(1),
        ranks: of(2),
        backed_up: of(3),
        control: of(4),
    })
}

/// One cell of Table 2.
pub struct BranchingResult {
    pub backup: Backup,
    pub branches: usize,
    pub returns: Vec<f64>,
}

/// Returns of the tree policy for each backup and each b, at depth `depth` and `lambda`,
/// `episodes` episodes each from the same seeds; `progress` hears about each finished cell.
pub fn branching(
    agent: &Agent,
    branches: &[usize],
    depth: usize,
    lambda: f64,
    episodes: usize,
    seed: u64,
    mut progress: impl FnMut(&BranchingResult),
) -> Result<Vec<BranchingResult>> {
    let never = AtomicBool::new(false);
    let mut results = Vec::new();
    for backup in [Backup::PiQ, Backup::Q] {
        for &b in branches {
            let params = TreeParams {
                depth,
                branches: b,
                lambda,
                delta: 1e-3,
                gamma: agent.cfg.gamma,
                backup,
            };
            let finished =
                agent.evaluate(episodes, seed, &TestPolicy::Tree(params), &never, |_, _| {})?;
            let result = BranchingResult {
                backup,
                branches: b,
                returns: finished.iter().map(|e| e.total_reward).collect(),
            };
            progress(&result);
            results.push(result);
        }
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pearson_by_hand() {
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]) - 1.0).abs() < 1e-12);
        assert!((pearson(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        // Deviations (−1.5, −.5, .5, 1.5) and (−1.5, .5, −.5, 1.5): Σxy = 4, Σx² = Σy² = 5.
        assert!((pearson(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]) - 0.8).abs() < 1e-12);
        assert!(pearson(&[1.0, 1.0], &[1.0, 2.0]).is_nan());
    }

    #[test]
    fn spearman_is_pearson_of_ranks_with_shared_ranks_for_ties() {
        assert_eq!(ranks(&[3.0, 1.0, 2.0, 1.0]), [3.0, 0.5, 2.0, 0.5]);
        // Monotone but not linear: the ranks agree perfectly, the values do not.
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y: Vec<f64> = x.iter().map(|v: &f64| v.powi(5)).collect();
        assert!((spearman(&x, &y) - 1.0).abs() < 1e-12);
        assert!(pearson(&x, &y) < 0.95);
        let reversed: Vec<f64> = y.iter().rev().copied().collect();
        assert!((spearman(&x, &reversed) + 1.0).abs() < 1e-12);
        assert!(
            spearman(&x, &[2.0; 5]).is_nan(),
            "a constant sample has no correlation"
        );
    }
}
