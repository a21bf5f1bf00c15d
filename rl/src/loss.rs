//! The objectives: PTN's `Σ_{i<d} β_i (L^{i,π} + α_v L^{i,v} + α_r L^{i,r})` (β₀ = d,
//! β_{i>0} = 1), PPN's Eq. (1), and PPO's clipped objective. PTN and PPN use Huber losses and
//! the grounded clipping of A.3: every depth-i estimate is clipped against the depth-0 estimate
//! at t+i under the parameters θ' that collected the data.

use tch::{Kind, Reduction, Tensor};

use crate::config::Algo;
use crate::model::{PpoNet, TreeNet, gaussian_entropy, gaussian_log_prob};

/// One iteration's samples as tensors (n rows), with each depth's target index and mask.
pub struct Batch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub advantages: Tensor,
    pub returns: Tensor,
    pub rewards: Tensor,
    /// θ' estimates: behaviour log-prob, depth-0 value and reward.
    pub old_log_probs: Tensor,
    pub old_values: Tensor,
    pub old_rewards: Tensor,
    /// `shifted[i]`: row of sample k's depth-i target; `masks[i]`: 1 where that term exists.
    pub shifted: Vec<Tensor>,
    pub masks: Vec<Tensor>,
}

/// Coefficients of the objective.
#[derive(Clone, Copy, Debug)]
pub struct LossConfig {
    pub algo: Algo,
    pub depth: usize,
    pub clip_epsilon: f64,
    pub value_coef: f64,
    pub reward_coef: f64,
    pub entropy_coef: f64,
}

/// Scalars logged per gradient step; per-depth lists hold one entry per depth.
#[derive(Clone, Debug, Default)]
pub struct LossStats {
    pub total: f64,
    pub policy: Vec<f64>,
    pub value: Vec<f64>,
    pub reward: Vec<f64>,
    pub entropy: f64,
    /// At depth 0: approximate KL(θ'‖θ) and the fraction of clipped ratios.
    pub approx_kl: f64,
    pub clip_fraction: f64,
}

/// Mean of `x` over the rows where `mask` is 1 (masked rows leave the mean, not zero it).
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    (x * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// Per-row `½·max(−ratio·A, −clip(ratio, 1±ε)·A)` (Eq. 2 without the entropy).
pub fn policy_term(ratio: &Tensor, advantage: &Tensor, epsilon: f64) -> Tensor {
    let unclipped = -(ratio * advantage);
    let clipped = -(ratio.clamp(1.0 - epsilon, 1.0 + epsilon) * advantage);
    unclipped.maximum(&clipped) * 0.5
}

/// Per-row `max(huber(ŷ − y), huber(ŷ_clip − y))` with `ŷ_clip = old + clip(ŷ − old, ±ε)`
/// (Eq. 3–4 with Huber in place of ½·L2).
pub fn clipped_huber(prediction: &Tensor, old: &Tensor, target: &Tensor, epsilon: f64) -> Tensor {
    let clipped = old + (prediction - old).clamp(-epsilon, epsilon);
    let a = prediction.huber_loss(target, Reduction::None, 1.0);
    let b = clipped.huber_loss(target, Reduction::None, 1.0);
    a.maximum(&b)
}

fn scalar(x: &Tensor) -> f64 {
    f64::try_from(x.detach()).unwrap_or(f64::NAN)
}

/// Depth-0 ratio diagnostics: approximate KL `E[(r − 1) − ln r]` and the clipped fraction.
fn ratio_stats(log_ratio: &Tensor, mask: &Tensor, epsilon: f64) -> (f64, f64) {
    tch::no_grad(|| {
        let ratio = log_ratio.exp();
        let kl = masked_mean(&(&ratio - 1.0 - log_ratio), mask);
        let clipped = (&ratio - 1.0).abs().gt(epsilon).to_kind(Kind::Float);
        (scalar(&kl), scalar(&masked_mean(&clipped, mask)))
    })
}

/// PTN's or PPN's loss on the minibatch rows `rows`, following the actions actually taken.
pub fn tree_loss(net: &TreeNet, batch: &Batch, rows: &Tensor, cfg: &LossConfig) -> (Tensor, LossStats) {
    let d = cfg.depth;
    let eps = cfg.clip_epsilon;
    let log_std = net.log_std();
    let entropy = gaussian_entropy(log_std);
    let mut stats = LossStats { entropy: scalar(&entropy), ..Default::default() };
    let mut state = net.encode(&batch.obs.index_select(0, rows));
    let mut total = Tensor::zeros([], (Kind::Float, tch::Device::Cpu));
    for i in 0..d {
        let at = batch.shifted[i].index_select(0, rows);
        let mask = batch.masks[i].index_select(0, rows);
        let action = batch.actions.index_select(0, &at);

        let log_ratio = gaussian_log_prob(&action, &net.policy_mean(&state), log_std)
            - batch.old_log_probs.index_select(0, &at);
        if i == 0 {
            (stats.approx_kl, stats.clip_fraction) = ratio_stats(&log_ratio, &mask, eps);
        }
        let advantage = batch.advantages.index_select(0, &at);
        let policy = masked_mean(
            &(policy_term(&log_ratio.exp(), &advantage, eps) - &entropy * cfg.entropy_coef),
            &mask,
        );
        let value = masked_mean(
            &clipped_huber(
                &net.value(&state),
                &batch.old_values.index_select(0, &at),
                &batch.returns.index_select(0, &at),
                eps,
            ),
            &mask,
        );
        let reward = masked_mean(
            &clipped_huber(
                &net.reward(&state, &action),
                &batch.old_rewards.index_select(0, &at),
                &batch.rewards.index_select(0, &at),
                eps,
            ),
            &mask,
        );
        stats.policy.push(scalar(&policy));
        stats.value.push(scalar(&value));
        stats.reward.push(scalar(&reward));

        let term = policy + value * cfg.value_coef + reward * cfg.reward_coef;
        let beta = match cfg.algo {
            Algo::Ptn if i == 0 => d as f64,
            _ => 1.0,
        };
        total = total + term * beta;
        // PTN needs the next abstract state only for a further depth; PPN also for its
        // extra depth-d value term.
        if i + 1 < d || cfg.algo == Algo::Ppn {
            state = net.transition(&state, &action);
        }
    }
    if cfg.algo == Algo::Ppn {
        let at = batch.shifted[d].index_select(0, rows);
        let mask = batch.masks[d].index_select(0, rows);
        let value = masked_mean(
            &clipped_huber(
                &net.value(&state),
                &batch.old_values.index_select(0, &at),
                &batch.returns.index_select(0, &at),
                eps,
            ),
            &mask,
        );
        stats.value.push(scalar(&value));
        total = total + value * cfg.value_coef;
    }
    stats.total = scalar(&total);
    (total, stats)
}

/// PPO's clipped surrogate with a clipped squared-error value loss (as in baselines' PPO2).
pub fn ppo_loss(net: &PpoNet, batch: &Batch, rows: &Tensor, cfg: &LossConfig) -> (Tensor, LossStats) {
    let eps = cfg.clip_epsilon;
    let obs = batch.obs.index_select(0, rows);
    let action = batch.actions.index_select(0, rows);
    let advantage = batch.advantages.index_select(0, rows);
    let log_ratio = gaussian_log_prob(&action, &net.policy_mean(&obs), net.log_std())
        - batch.old_log_probs.index_select(0, rows);
    let ratio = log_ratio.exp();
    let surrogate = (-(&ratio * &advantage)).maximum(&-(ratio.clamp(1.0 - eps, 1.0 + eps) * &advantage));
    let policy = surrogate.mean(Kind::Float);

    let value = net.value(&obs);
    let old = batch.old_values.index_select(0, rows);
    let returns = batch.returns.index_select(0, rows);
    let clipped = &old + (&value - &old).clamp(-eps, eps);
    let value_loss = (&value - &returns).square().maximum(&(clipped - &returns).square()).mean(Kind::Float) * 0.5;
    let entropy = gaussian_entropy(net.log_std());

    let ones = Tensor::ones_like(&advantage);
    let (approx_kl, clip_fraction) = ratio_stats(&log_ratio, &ones, eps);
    let total = &policy + &value_loss * cfg.value_coef - &entropy * cfg.entropy_coef;
    let stats = LossStats {
        total: scalar(&total),
        policy: vec![scalar(&policy)],
        value: vec![scalar(&value_loss)],
        reward: vec![],
        entropy: scalar(&entropy),
        approx_kl,
        clip_fraction,
    };
    (total, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, nn};

    fn t(values: &[f32]) -> Tensor {
        Tensor::from_slice(values)
    }

    fn values(x: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(x.contiguous()).unwrap()
    }

    fn assert_close(got: &[f32], expected: &[f32]) {
        assert!(
            got.len() == expected.len() && got.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-5),
            "{got:?} vs {expected:?}"
        );
    }

    #[test]
    fn policy_term_takes_the_pessimistic_branch() {
        // ε = 0.2. Positive advantage: a ratio above 1.2 is clipped; negative: below 0.8 is.
        let ratio = t(&[1.5, 1.1, 0.5, 0.5, 1.5]);
        let adv = t(&[2.0, 2.0, 2.0, -2.0, -2.0]);
        let got = values(&policy_term(&ratio, &adv, 0.2));
        // ½·max(−r·A, −clip(r)·A):
        //  r=1.5,A=2: max(−3, −2.4) = −2.4 → −1.2 (clipped)
        //  r=1.1,A=2: max(−2.2, −2.2) → −1.1 (inside)
        //  r=0.5,A=2: max(−1, −1.6) = −1 → −0.5 (unclipped is worse)
        //  r=0.5,A=−2: max(1, 1.6) = 1.6 → 0.8 (clipped)
        //  r=1.5,A=−2: max(3, 2.4) = 3 → 1.5 (unclipped is worse)
        assert_close(&got, &[-1.2, -1.1, -0.5, 0.8, 1.5]);
    }

    #[test]
    fn clipped_huber_is_grounded_on_the_old_estimate() {
        let old = t(&[0.0, 0.0, 0.0, 0.0]);
        let pred = t(&[0.1, 1.0, 1.0, -3.0]);
        let target = t(&[0.0, 0.0, 2.0, 0.0]);
        let got = values(&clipped_huber(&pred, &old, &target, 0.2));
        //  pred .1 (inside the clip): huber(.1) = .005
        //  pred 1 → clipped .2, target 0: max(huber(1)=.5, huber(.2)=.02) = .5
        //  pred 1 → clipped .2, target 2: max(huber(−1)=.5, huber(−1.8)=1.3) = 1.3 (clip branch)
        //  pred −3 → clipped −.2: max(huber(−3)=2.5, huber(−.2)=.02) = 2.5 (linear part)
        assert_close(&got, &[0.005, 0.5, 1.3, 2.5]);
    }

    #[test]
    fn masked_rows_leave_the_mean() {
        let x = t(&[1.0, 2.0, 100.0]);
        assert_eq!(scalar(&masked_mean(&x, &t(&[1.0, 1.0, 0.0]))), 1.5);
        assert_eq!(scalar(&masked_mean(&x, &t(&[0.0, 0.0, 0.0]))), 0.0);
    }

    /// A tiny random net and a batch of 6 steps of one environment with an episode end at t=3.
    fn fixture(algo: Algo, depth: usize) -> (nn::VarStore, TreeNet, Batch, LossConfig) {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TreeNet::new(&vs.root(), 3, 2, 8, 4);
        let n = 6usize;
        let opts = (Kind::Float, Device::Cpu);
        let terminated = [false, false, false, true, false, false];
        let masks = crate::targets::lookahead_masks(&terminated, &[false; 6], 1, depth);
        let batch = Batch {
            obs: Tensor::randn([n as i64, 3], opts),
            actions: Tensor::randn([n as i64, 2], opts),
            advantages: Tensor::randn([n as i64], opts),
            returns: Tensor::randn([n as i64], opts),
            rewards: Tensor::randn([n as i64], opts),
            old_log_probs: Tensor::randn([n as i64], opts) - 2.0,
            old_values: Tensor::randn([n as i64], opts),
            old_rewards: Tensor::randn([n as i64], opts),
            shifted: (0..=depth)
                .map(|i| Tensor::from_slice(&crate::targets::shifted_indices(n, 1, i)))
                .collect(),
            masks: masks.iter().map(|m| Tensor::from_slice(&m.iter().map(|&b| b as i32 as f32).collect::<Vec<_>>())).collect(),
        };
        let cfg = LossConfig { algo, depth, clip_epsilon: 0.2, value_coef: 0.5, reward_coef: 0.7, entropy_coef: 0.01 };
        (vs, net, batch, cfg)
    }

    #[test]
    fn ptn_weights_depth_zero_by_d_and_deeper_terms_by_one() {
        let (_vs, net, batch, cfg) = fixture(Algo::Ptn, 3);
        let rows = Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]);
        let (loss, stats) = tree_loss(&net, &batch, &rows, &cfg);
        let term = |i: usize| stats.policy[i] + 0.5 * stats.value[i] + 0.7 * stats.reward[i];
        let expected = 3.0 * term(0) + term(1) + term(2);
        assert_eq!(stats.policy.len(), 3);
        assert!((scalar(&loss) - expected).abs() < 1e-5, "{} vs {expected}", scalar(&loss));
    }

    #[test]
    fn ppn_adds_the_depth_d_value_term_without_beta() {
        let (_vs, net, batch, cfg) = fixture(Algo::Ppn, 2);
        let rows = Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]);
        let (loss, stats) = tree_loss(&net, &batch, &rows, &cfg);
        assert_eq!(stats.value.len(), 3, "values at depths 0, 1 and the extra depth 2");
        let term = |i: usize| stats.policy[i] + 0.5 * stats.value[i] + 0.7 * stats.reward[i];
        let expected = term(0) + term(1) + 0.5 * stats.value[2];
        assert!((scalar(&loss) - expected).abs() < 1e-5, "{} vs {expected}", scalar(&loss));
    }

    fn transition_grad_norm(vs: &nn::VarStore) -> f64 {
        vs.variables()
            .iter()
            .filter(|(name, _)| name.starts_with("transition"))
            .map(|(_, v)| {
                let g = v.grad();
                if g.defined() { scalar(&g.norm()) } else { 0.0 }
            })
            .sum()
    }

    #[test]
    fn only_deeper_terms_train_the_transition_module() {
        // d = 1: only i = 0 terms exist, which never pass through the transition.
        let (vs, net, batch, cfg) = fixture(Algo::Ptn, 1);
        let rows = Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]);
        tree_loss(&net, &batch, &rows, &cfg).0.backward();
        assert_eq!(transition_grad_norm(&vs), 0.0);
        let encoder_grad: f64 = vs.variables().iter().filter(|(n, _)| n.starts_with("encoder"))
            .map(|(_, v)| scalar(&v.grad().norm())).sum();
        assert!(encoder_grad > 0.0);

        // d = 2: the i = 1 terms read ŝ¹ = f_tr(ŝ⁰, a_t).
        let (vs, net, batch, cfg) = fixture(Algo::Ptn, 2);
        tree_loss(&net, &batch, &rows, &cfg).0.backward();
        assert!(transition_grad_norm(&vs) > 0.0);
    }

    #[test]
    fn a_masked_depth_contributes_nothing() {
        // Rows 3 and 5 have no depth-1 term (episode end at t=3, data end after t=5): a batch
        // of only those rows has zero depth-1 losses whatever the targets hold.
        let (_vs, net, batch, cfg) = fixture(Algo::Ptn, 2);
        let rows = Tensor::from_slice(&[3i64, 5]);
        let (_, stats) = tree_loss(&net, &batch, &rows, &cfg);
        assert_eq!((stats.policy[1], stats.value[1], stats.reward[1]), (0.0, 0.0, 0.0));
        assert!(stats.value[0] > 0.0);
    }
}
