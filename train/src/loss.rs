//! The objectives: PTN's `Σ_{i<d} β_i (L^{i,π} + α_v L^{i,v} + α_r L^{i,r})` (β₀ = d,
//! β_{i>0} = 1), PPN's Eq. (1), and PPO's clipped objective. PTN and PPN use Huber losses and
//! the grounded clipping of A.3: every depth-i estimate is clipped against the depth-0 estimate
//! at t+i under the parameters θ' that collected the data.
//!
//! Written here with libtorch's autograd, as the plain statement of each objective; the
//! learner takes its steps through [`crate::backprop`], which computes the same losses and
//! their gradients by hand, and whose tests hold it to these.

use crate::report::LossStats;
use tch::{Kind, Reduction, Tensor};

use ptn_model::config::Algo;
use ptn_model::networks::{PpoNet, TreeNet, gaussian_entropy, gaussian_log_prob};

/// One iteration's samples as tensors, packed per look-ahead depth so that a minibatch
/// gathers each depth's targets with one `index_select`.
pub struct Batch {
    /// `[n, obs_dim]` normalised observations.
    pub obs: Tensor,
    /// `lookahead[i]`, for i in 0..=d: row k holds sample k's depth-i targets, columns
    /// `[a_{t+i} (act_dim) | A_{t+i}, R_{t+i}, r_{t+i}, log π_θ'(a_{t+i}), v⁰_θ'(t+i), r̂⁰_θ'(t+i), mask]`.
    pub lookahead: Vec<Tensor>,
    pub act_dim: i64,
}

/// Per-sample inputs of [`Batch::new`], each of length n (actions n × act_dim), step-major.
pub struct Samples<'a> {
    pub obs: Tensor,
    pub actions: &'a [f32],
    pub advantages: &'a [f32],
    pub returns: &'a [f32],
    pub rewards: &'a [f32],
    pub old_log_probs: &'a [f32],
    pub old_values: &'a [f32],
    pub old_rewards: &'a [f32],
    /// `masks[i][k]`: sample k has a depth-i term (see `targets::lookahead_masks`).
    pub masks: &'a [Vec<bool>],
    pub num_envs: usize,
}

/// Columns after the action in a look-ahead row.
pub mod columns {
    pub const ADVANTAGE: usize = 0;
    pub const RETURN: usize = 1;
    pub const REWARD: usize = 2;
    pub const OLD_LOG_PROB: usize = 3;
    pub const OLD_VALUE: usize = 4;
    pub const OLD_REWARD: usize = 5;
    pub const MASK: usize = 6;
    pub const COUNT: usize = 7;
}
use columns::{ADVANTAGE, MASK, OLD_LOG_PROB, OLD_REWARD, OLD_VALUE, RETURN, REWARD};
const TARGET_COLUMNS: i64 = columns::COUNT as i64;

impl Batch {
    /// The same tensors, for another thread of the update to read.
    pub fn shallow_clone(&self) -> Batch {
        Batch {
            obs: self.obs.shallow_clone(),
            lookahead: self.lookahead.iter().map(Tensor::shallow_clone).collect(),
            act_dim: self.act_dim,
        }
    }

    pub fn new(s: Samples) -> Batch {
        let n = s.advantages.len();
        let act_dim = s.actions.len() / n;
        let lookahead = s
            .masks
            .iter()
            .enumerate()
            .map(|(i, mask)| {
                let row_len = act_dim + TARGET_COLUMNS as usize;
                let mut packed = Vec::with_capacity(n * row_len);
                for (k, &present) in mask.iter().enumerate() {
                    let j = crate::targets::shifted_index(k, n, s.num_envs, i);
                    packed.extend_from_slice(&s.actions[j * act_dim..(j + 1) * act_dim]);
                    packed.extend_from_slice(&[
                        s.advantages[j],
                        s.returns[j],
                        s.rewards[j],
                        s.old_log_probs[j],
                        s.old_values[j],
                        s.old_rewards[j],
                        present as u8 as f32,
                    ]);
                }
                Tensor::from_slice(&packed).view([n as i64, row_len as i64])
            })
            .collect();
        Batch {
            obs: s.obs,
            lookahead,
            act_dim: act_dim as i64,
        }
    }
}

/// One depth's minibatch rows, split into named columns.
struct Depth {
    action: Tensor,
    targets: Tensor,
}

impl Depth {
    fn gather(batch: &Batch, i: usize, rows: &Tensor) -> Depth {
        let packed = batch.lookahead[i].index_select(0, rows);
        Depth {
            action: packed.narrow(1, 0, batch.act_dim),
            targets: packed.narrow(1, batch.act_dim, TARGET_COLUMNS),
        }
    }

    fn column(&self, c: usize) -> Tensor {
        self.targets.select(1, c as i64)
    }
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

impl LossConfig {
    pub fn of(cfg: &ptn_model::Config) -> LossConfig {
        LossConfig {
            algo: cfg.algo,
            depth: cfg.depth,
            clip_epsilon: cfg.clip_epsilon,
            value_coef: cfg.value_coef,
            reward_coef: cfg.reward_coef,
            entropy_coef: cfg.entropy_coef,
        }
    }
}

/// Mean of `x` over the rows where `mask` is 1 (masked rows leave the mean, not zero it).
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    (x * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// Per-row `½·max(−ratio·A, −clip(ratio, 1±ε)·A)` (Eq. 2 without the entropy), computed as
/// `−½·min(ratio·A, clip(ratio)·A)`.
pub fn policy_term(ratio: &Tensor, advantage: &Tensor, epsilon: f64) -> Tensor {
    let unclipped = ratio * advantage;
    let clipped = ratio.clamp(1.0 - epsilon, 1.0 + epsilon) * advantage;
    unclipped.minimum(&clipped) * -0.5
}

/// Per-row `max(huber(ŷ − y), huber(ŷ_clip − y))` with `ŷ_clip = old + clip(ŷ − old, ±ε)`
/// (Eq. 3–4 with Huber in place of ½·L2).
pub fn clipped_huber(prediction: &Tensor, old: &Tensor, target: &Tensor, epsilon: f64) -> Tensor {
    let clipped = old + (prediction - old).clamp(-epsilon, epsilon);
    let a = prediction.huber_loss(target, Reduction::None, 1.0);
    let b = clipped.huber_loss(target, Reduction::None, 1.0);
    a.maximum(&b)
}

/// A minibatch's loss, and its logged statistics on demand (kept apart so that a backward
/// pass can consume the total first).
pub struct Loss {
    pub total: Tensor,
    stats: Box<dyn FnOnce() -> LossStats>,
}

impl Loss {
    pub fn stats(self) -> LossStats {
        let mut stats = (self.stats)();
        stats.total = scalar(&self.total);
        stats
    }
}

fn scalar(x: &Tensor) -> f64 {
    f64::try_from(x.detach()).unwrap_or(f64::NAN)
}

/// Depth-0 ratio diagnostics over the first `m` rows: approximate KL `E[(r − 1) − ln r]` and
/// the clipped fraction.
fn ratio_stats(log_ratio: &Tensor, mask: &Tensor, epsilon: f64) -> (f64, f64) {
    tch::no_grad(|| {
        let ratio = log_ratio.exp();
        let kl = masked_mean(&(&ratio - 1.0 - log_ratio), mask);
        let clipped = (&ratio - 1.0).abs().gt(epsilon).to_kind(Kind::Float);
        (scalar(&kl), scalar(&masked_mean(&clipped, mask)))
    })
}

/// PTN's or PPN's loss on the minibatch rows `rows`, following the actions actually taken.
///
/// The abstract states ŝ⁰ … ŝ^{d−1} are unrolled one transition at a time, then the heads and
/// per-row losses of all depths run as one batch of d·M rows; each row is weighted by
/// `β_i · mask / (rows present at depth i)`, which makes the sum PTN's
/// `Σ_i β_i (L^{i,π} + α_v L^{i,v} + α_r L^{i,r})` with masked rows out of each depth's mean.
pub fn tree_loss(net: &TreeNet, batch: &Batch, rows: &Tensor, cfg: &LossConfig) -> Loss {
    let d = cfg.depth;
    let eps = cfg.clip_epsilon;
    let m = rows.size()[0];
    let depths: Vec<Depth> = (0..=d).map(|i| Depth::gather(batch, i, rows)).collect();
    let mut states = vec![net.encode(&batch.obs.index_select(0, rows))];
    let unroll = if cfg.algo == Algo::Ppn { d } else { d - 1 };
    for i in 0..unroll {
        let next = net.transition(&states[i], &depths[i].action);
        states.push(next);
    }

    let state = Tensor::cat(&states[..d], 0);
    let action = Tensor::cat(
        &depths[..d]
            .iter()
            .map(|x| x.action.shallow_clone())
            .collect::<Vec<_>>(),
        0,
    );
    let targets = Tensor::cat(
        &depths[..d]
            .iter()
            .map(|x| x.targets.shallow_clone())
            .collect::<Vec<_>>(),
        0,
    );
    let column = |c: usize| targets.select(1, c as i64);
    let mask = column(MASK);

    let log_std = net.log_std();
    let entropy = gaussian_entropy(log_std);
    let log_ratio =
        gaussian_log_prob(&action, &net.policy_mean(&state), log_std) - column(OLD_LOG_PROB);
    let mut policy = policy_term(&log_ratio.exp(), &column(ADVANTAGE), eps);
    if cfg.entropy_coef != 0.0 {
        policy -= &entropy * cfg.entropy_coef;
    }
    let value = clipped_huber(&net.value(&state), &column(OLD_VALUE), &column(RETURN), eps);
    let reward = clipped_huber(
        &net.reward(&state, &action),
        &column(OLD_REWARD),
        &column(REWARD),
        eps,
    );

    let beta: Vec<f32> = (0..d)
        .map(|i| {
            if cfg.algo == Algo::Ptn && i == 0 {
                d as f32
            } else {
                1.0
            }
        })
        .collect();
    let by_depth = mask.view([d as i64, m]);
    let present = by_depth
        .sum_dim_intlist([1].as_slice(), false, Kind::Float)
        .clamp_min(1.0);
    let weight = (&by_depth * (Tensor::from_slice(&beta) / &present).unsqueeze(1)).view([-1]);
    let per_row = &policy + &value * cfg.value_coef + &reward * cfg.reward_coef;
    let mut total = (per_row * &weight).sum(Kind::Float);

    // Eq. (1)'s extra value term at depth d, without β.
    let extra_value = (cfg.algo == Algo::Ppn).then(|| {
        let last = &depths[d];
        masked_mean(
            &clipped_huber(
                &net.value(&states[d]),
                &last.column(OLD_VALUE),
                &last.column(RETURN),
                eps,
            ),
            &last.column(MASK),
        )
    });
    if let Some(value_d) = &extra_value {
        total += value_d * cfg.value_coef;
    }

    let stats = move || {
        tch::no_grad(|| {
            let depth_means = |x: &Tensor| -> Vec<f64> {
                let sums = (x.view([d as i64, m]) * &by_depth).sum_dim_intlist(
                    [1].as_slice(),
                    false,
                    Kind::Float,
                );
                Vec::<f32>::try_from(sums / &present)
                    .expect("converts")
                    .into_iter()
                    .map(f64::from)
                    .collect()
            };
            let first = |x: &Tensor| x.narrow(0, 0, m);
            let (approx_kl, clip_fraction) = ratio_stats(&first(&log_ratio), &first(&mask), eps);
            let mut value = depth_means(&value);
            value.extend(extra_value.iter().map(scalar));
            LossStats {
                total: 0.0,
                policy: depth_means(&policy),
                value,
                reward: depth_means(&reward),
                entropy: scalar(&entropy),
                approx_kl,
                clip_fraction,
            }
        })
    };
    Loss {
        total,
        stats: Box::new(stats),
    }
}

/// PPO's clipped surrogate with a clipped squared-error value loss (as in baselines' PPO2).
pub fn ppo_loss(net: &PpoNet, batch: &Batch, rows: &Tensor, cfg: &LossConfig) -> Loss {
    let eps = cfg.clip_epsilon;
    let obs = batch.obs.index_select(0, rows);
    let now = Depth::gather(batch, 0, rows);
    let advantage = now.column(ADVANTAGE);
    let log_ratio = gaussian_log_prob(&now.action, &net.policy_mean(&obs), net.log_std())
        - now.column(OLD_LOG_PROB);
    let ratio = log_ratio.exp();
    let surrogate =
        (-(&ratio * &advantage)).maximum(&-(ratio.clamp(1.0 - eps, 1.0 + eps) * &advantage));
    let policy = surrogate.mean(Kind::Float);

    let value = net.value(&obs);
    let old = now.column(OLD_VALUE);
    let returns = now.column(RETURN);
    let clipped = &old + (&value - &old).clamp(-eps, eps);
    let value_loss = (&value - &returns)
        .square()
        .maximum(&(clipped - &returns).square())
        .mean(Kind::Float)
        * 0.5;
    let entropy = gaussian_entropy(net.log_std());

    let total = &policy + &value_loss * cfg.value_coef - &entropy * cfg.entropy_coef;
    let stats = move || {
        let (approx_kl, clip_fraction) =
            ratio_stats(&log_ratio, &Tensor::ones_like(&advantage), eps);
        LossStats {
            total: 0.0,
            policy: vec![scalar(&policy)],
            value: vec![scalar(&value_loss)],
            reward: vec![],
            entropy: scalar(&entropy),
            approx_kl,
            clip_fraction,
        }
    };
    Loss {
        total,
        stats: Box::new(stats),
    }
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
            got.len() == expected.len()
                && got.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-5),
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
        let random = |len: i64| {
            Vec::<f32>::try_from(Tensor::randn([len], (Kind::Float, Device::Cpu))).unwrap()
        };
        let terminated = [false, false, false, true, false, false];
        let masks = crate::targets::lookahead_masks(&terminated, &[false; 6], 1, depth);
        let (actions, adv, ret, rew, old_v, old_r) = (
            random(12),
            random(6),
            random(6),
            random(6),
            random(6),
            random(6),
        );
        let old_logp: Vec<f32> = random(6).iter().map(|x| x - 2.0).collect();
        let batch = Batch::new(Samples {
            obs: Tensor::randn([6, 3], (Kind::Float, Device::Cpu)),
            actions: &actions,
            advantages: &adv,
            returns: &ret,
            rewards: &rew,
            old_log_probs: &old_logp,
            old_values: &old_v,
            old_rewards: &old_r,
            masks: &masks,
            num_envs: 1,
        });
        let cfg = LossConfig {
            algo,
            depth,
            clip_epsilon: 0.2,
            value_coef: 0.5,
            reward_coef: 0.7,
            entropy_coef: 0.01,
        };
        (vs, net, batch, cfg)
    }

    #[test]
    fn ptn_weights_depth_zero_by_d_and_deeper_terms_by_one() {
        let (_vs, net, batch, cfg) = fixture(Algo::Ptn, 3);
        let rows = Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]);
        let stats = tree_loss(&net, &batch, &rows, &cfg).stats();
        let term = |i: usize| stats.policy[i] + 0.5 * stats.value[i] + 0.7 * stats.reward[i];
        let expected = 3.0 * term(0) + term(1) + term(2);
        assert_eq!(stats.policy.len(), 3);
        assert!(
            (stats.total - expected).abs() < 1e-5,
            "{} vs {expected}",
            stats.total
        );
    }

    #[test]
    fn ppn_adds_the_depth_d_value_term_without_beta() {
        let (_vs, net, batch, cfg) = fixture(Algo::Ppn, 2);
        let rows = Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]);
        let stats = tree_loss(&net, &batch, &rows, &cfg).stats();
        assert_eq!(
            stats.value.len(),
            3,
            "values at depths 0, 1 and the extra depth 2"
        );
        let term = |i: usize| stats.policy[i] + 0.5 * stats.value[i] + 0.7 * stats.reward[i];
        let expected = term(0) + term(1) + 0.5 * stats.value[2];
        assert!(
            (stats.total - expected).abs() < 1e-5,
            "{} vs {expected}",
            stats.total
        );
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
        tree_loss(&net, &batch, &rows, &cfg).total.backward();
        assert_eq!(transition_grad_norm(&vs), 0.0);
        let encoder_grad: f64 = vs
            .variables()
            .iter()
            .filter(|(n, _)| n.starts_with("encoder"))
            .map(|(_, v)| scalar(&v.grad().norm()))
            .sum();
        assert!(encoder_grad > 0.0);

        // d = 2: the i = 1 terms read ŝ¹ = f_tr(ŝ⁰, a_t).
        let (vs, net, batch, cfg) = fixture(Algo::Ptn, 2);
        tree_loss(&net, &batch, &rows, &cfg).total.backward();
        assert!(transition_grad_norm(&vs) > 0.0);
    }

    #[test]
    fn a_masked_depth_contributes_nothing() {
        // Rows 3 and 5 have no depth-1 term (episode end at t=3, data end after t=5): a batch
        // of only those rows has zero depth-1 losses whatever the targets hold.
        let (_vs, net, batch, cfg) = fixture(Algo::Ptn, 2);
        let rows = Tensor::from_slice(&[3i64, 5]);
        let stats = tree_loss(&net, &batch, &rows, &cfg).stats();
        assert_eq!(
            (stats.policy[1], stats.value[1], stats.reward[1]),
            (0.0, 0.0, 0.0)
        );
        assert!(stats.policy[0] != 0.0, "depth 0 is present for both rows");
        assert!(stats.value[0] > 0.0);
    }
}
