//! Decision-time tree planning over the learned implicit model (§3.2, Algorithm 1).
//!
//! From ŝ = f_enc(x), each node samples b actions from π, and the core module predicts each
//! child's reward r̂, next abstract state ŝ' and value v̂(ŝ'). The tree is expanded level by
//! level as one batched forward per depth (b^d leaves, for many observations at once), then
//! backed up from the leaves:
//!
//! * Q-backup (Eq. 5–6): `Q_j = r̂_j + γ·V_j`;
//! * π-Q-backup (Eq. 7–8): `Q_j = √((r̂_j + γ·V_j)·π(â_j|s))`, where, if any `r̂_j + γ·V_j ≤ 0`
//!   among a node's children, all of them are first shifted by `|min| + δ` (footnote 3);
//!
//! with `V = v̂` at the leaves and `V = (1−λ)·v̂ + λ·max_j Q_j` above them. The action taken is
//! the root branch with the largest backed-up value.

use tch::{Kind, Tensor};

use ptn_model::networks::TreeNet;

/// The pieces of the implicit model the planner calls.
pub trait ImplicitModel {
    fn encode(&self, obs: &Tensor) -> Tensor;
    fn transition(&self, state: &Tensor, action: &Tensor) -> Tensor;
    fn reward(&self, state: &Tensor, action: &Tensor) -> Tensor;
    fn value(&self, state: &Tensor) -> Tensor;
    fn policy_mean(&self, state: &Tensor) -> Tensor;
    fn log_std(&self) -> Tensor;
}

impl ImplicitModel for TreeNet {
    fn encode(&self, obs: &Tensor) -> Tensor {
        TreeNet::encode(self, obs)
    }
    fn transition(&self, state: &Tensor, action: &Tensor) -> Tensor {
        TreeNet::transition(self, state, action)
    }
    fn reward(&self, state: &Tensor, action: &Tensor) -> Tensor {
        TreeNet::reward(self, state, action)
    }
    fn value(&self, state: &Tensor) -> Tensor {
        TreeNet::value(self, state)
    }
    fn policy_mean(&self, state: &Tensor) -> Tensor {
        TreeNet::policy_mean(self, state)
    }
    fn log_std(&self) -> Tensor {
        TreeNet::log_std(self).shallow_clone()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backup {
    /// Eq. 5–6: the branch with the largest `r̂ + γV`.
    Q,
    /// Eq. 7–8: the branch with the largest `√((r̂ + γV)·π(a|s))`.
    PiQ,
}

/// Parameters of the test-time tree.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TreeParams {
    /// d: levels of expansion.
    pub depth: usize,
    /// b: actions sampled from π at each node.
    pub branches: usize,
    pub lambda: f64,
    /// δ of the π-Q shift.
    pub delta: f64,
    pub gamma: f64,
    pub backup: Backup,
}

impl TreeParams {
    /// The paper's test policy: π-Q-backup, d = 2, b = 5, λ = 0.95.
    pub fn paper(gamma: f64) -> TreeParams {
        TreeParams {
            depth: 2,
            branches: 5,
            lambda: 0.95,
            delta: 1e-3,
            gamma,
            backup: Backup::PiQ,
        }
    }

    /// Leaves of one observation's tree, b^d.
    pub fn leaves(&self) -> u128 {
        (self.branches as u128).saturating_pow(self.depth as u32)
    }
}

/// The children of one level's nodes: `nodes` parents × `b` children each.
pub struct Level {
    /// `[nodes, b, act_dim]` sampled actions.
    pub actions: Tensor,
    /// `[nodes, b]` log π(â_j | parent).
    pub log_density: Tensor,
    /// `[nodes, b]` r̂(parent, â_j).
    pub rewards: Tensor,
    /// `[nodes, b]` v̂ of each child's abstract state.
    pub values: Tensor,
}

/// The planner's answer for a batch of observations.
pub struct Plan {
    /// `[B, act_dim]` the chosen root branch's action.
    pub actions: Tensor,
    /// `[B, b, act_dim]` the root branches' actions.
    pub root_actions: Tensor,
    /// `[B, b]` their backed-up values.
    pub root_values: Tensor,
}

/// Expands the tree for a batch of observations, drawing the standard-normal noise of every
/// sampled action from `noise` (called once per level with the number of values wanted).
pub fn expand(
    model: &impl ImplicitModel,
    obs: &Tensor,
    params: &TreeParams,
    noise: &mut impl FnMut(usize) -> Vec<f32>,
) -> Vec<Level> {
    let b = params.branches as i64;
    let log_std = model.log_std();
    let std = log_std.exp();
    let act_dim = log_std.size()[0];
    let log_norm =
        log_std.sum(Kind::Float) + 0.5 * act_dim as f64 * (2.0 * std::f64::consts::PI).ln();
    let mut states = model.encode(obs);
    let mut levels = Vec::with_capacity(params.depth);
    for _ in 0..params.depth {
        let nodes = states.size()[0];
        let latent = states.size()[1];
        let z =
            Tensor::from_slice(&noise((nodes * b * act_dim) as usize)).view([nodes, b, act_dim]);
        let actions = model.policy_mean(&states).unsqueeze(1) + &z * &std;
        let log_density = z
            .square()
            .sum_dim_intlist([-1].as_slice(), false, Kind::Float)
            * -0.5
            - &log_norm;
        let parents = states
            .unsqueeze(1)
            .expand([nodes, b, latent], false)
            .reshape([nodes * b, latent]);
        let flat_actions = actions.reshape([nodes * b, act_dim]);
        let rewards = model.reward(&parents, &flat_actions).view([nodes, b]);
        states = model.transition(&parents, &flat_actions);
        let values = model.value(&states).view([nodes, b]);
        levels.push(Level {
            actions,
            log_density,
            rewards,
            values,
        });
    }
    levels
}

/// Backs the tree up to the root branches' values `[B, b]` (see the module docs).
pub fn backup(levels: &[Level], params: &TreeParams) -> Tensor {
    let (gamma, lambda) = (params.gamma, params.lambda);
    // V of the deepest level's children: their own value estimate.
    let mut child_values = levels.last().expect("depth ≥ 1").values.shallow_clone();
    for (i, level) in levels.iter().enumerate().rev() {
        let q = &level.rewards + &child_values * gamma;
        let q = match params.backup {
            Backup::Q => q,
            Backup::PiQ => {
                let min = q.amin([-1].as_slice(), true);
                let shift = (min.abs() + params.delta) * min.le(0.0).to_kind(Kind::Float);
                // √(q·π) as exp(½(ln q + ln π)), which stays finite for tiny densities.
                (((q + shift).log() + &level.log_density) * 0.5).exp()
            }
        };
        if i == 0 {
            return q;
        }
        // These nodes are the children of the level above: V = (1−λ)·v̂ + λ·max_j Q_j.
        let nodes = q.size()[0];
        let best = q.amax([-1].as_slice(), false);
        let parent_level = &levels[i - 1];
        let own_values = parent_level.values.reshape([nodes]);
        let v = own_values * (1.0 - lambda) + best * lambda;
        child_values = v.view(parent_level.values.size().as_slice());
    }
    unreachable!("the loop returns at the root")
}

/// Plans for a batch of observations: expand, back up, take each root's best branch.
pub fn plan(
    model: &impl ImplicitModel,
    obs: &Tensor,
    params: &TreeParams,
    noise: &mut impl FnMut(usize) -> Vec<f32>,
) -> Plan {
    tch::no_grad(|| {
        let levels = expand(model, obs, params, noise);
        let root_values = backup(&levels, params);
        let best = root_values.argmax(-1, false);
        let root_actions = levels[0].actions.shallow_clone();
        let act_dim = root_actions.size()[2];
        let index = best.view([-1, 1, 1]).expand([-1, 1, act_dim], false);
        let actions = root_actions.gather(1, &index, false).squeeze_dim(1);
        Plan {
            actions,
            root_actions,
            root_values,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(values: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(values).view(shape)
    }

    fn values(x: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(x.contiguous().view([-1])).unwrap()
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() < 1e-4 * (1.0 + y.abs()))
    }

    /// One observation, b = 2, d = 2: root children A, B; A's children A1, A2; B's B1, B2.
    fn tree(log_density: [f32; 2]) -> Vec<Level> {
        let ld = log_density;
        vec![
            Level {
                actions: Tensor::zeros([1, 2, 1], (Kind::Float, tch::Device::Cpu)),
                log_density: t(&ld, &[1, 2]),
                rewards: t(&[1.0, 2.0], &[1, 2]), // r̂(root, A), r̂(root, B)
                values: t(&[10.0, 4.0], &[1, 2]), // v̂(A), v̂(B)
            },
            Level {
                actions: Tensor::zeros([2, 2, 1], (Kind::Float, tch::Device::Cpu)),
                log_density: t(&[ld[0], ld[1], ld[0], ld[1]], &[2, 2]),
                rewards: t(&[0.0, 1.0, 3.0, -1.0], &[2, 2]), // A1, A2, B1, B2
                values: t(&[2.0, 1.0, 6.0, 0.0], &[2, 2]),
            },
        ]
    }

    fn params(backup: Backup, lambda: f64) -> TreeParams {
        TreeParams {
            depth: 2,
            branches: 2,
            lambda,
            delta: 0.1,
            gamma: 0.5,
            backup,
        }
    }

    #[test]
    fn q_backup_by_hand() {
        // Leaves: q(A1) = 0 + .5·2 = 1, q(A2) = 1 + .5·1 = 1.5, q(B1) = 3 + 3 = 6, q(B2) = −1.
        // λ = 0.5: V(A) = .5·10 + .5·1.5 = 5.75, V(B) = .5·4 + .5·6 = 5.
        // Root: Q(A) = 1 + .5·5.75 = 3.875, Q(B) = 2 + .5·5 = 4.5.
        let q = backup(&tree([0.0, 0.0]), &params(Backup::Q, 0.5));
        assert!(close(&values(&q), &[3.875, 4.5]), "{:?}", values(&q));
        // λ = 0: the leaves do not matter, V = v̂: Q(A) = 1 + 5 = 6, Q(B) = 2 + 2 = 4.
        let q = backup(&tree([0.0, 0.0]), &params(Backup::Q, 0.0));
        assert!(close(&values(&q), &[6.0, 4.0]), "{:?}", values(&q));
        // λ = 1: V = max Q below: V(A) = 1.5, V(B) = 6 → Q(A) = 1.75, Q(B) = 5.
        let q = backup(&tree([0.0, 0.0]), &params(Backup::Q, 1.0));
        assert!(close(&values(&q), &[1.75, 5.0]), "{:?}", values(&q));
    }

    #[test]
    fn pi_q_backup_by_hand_with_the_negative_shift() {
        // π(first child) = 0.5, π(second) = 0.25 at every node; δ = 0.1, λ = 0.5.
        let ld = [0.5f32.ln(), 0.25f32.ln()];
        // A's children: q = (1, 1.5), all positive: Q = (√(1·.5), √(1.5·.25)) = (.70711, .61237).
        // B's children: q = (6, −1): shift by |−1| + .1 = 1.1 → (7.1, .1): Q = (√3.55, √.025)
        //   = (1.88414, .15811).
        // V(A) = .5·10 + .5·.70711 = 5.35355; V(B) = .5·4 + .5·1.88414 = 2.94207.
        // Root: q = (1 + .5·5.35355, 2 + .5·2.94207) = (3.67678, 3.47104), positive:
        // Q = (√(3.67678·.5), √(3.47104·.25)) = (1.35587, .93154).
        let q = backup(&tree(ld), &params(Backup::PiQ, 0.5));
        assert!(close(&values(&q), &[1.35587, 0.93154]), "{:?}", values(&q));
    }

    /// A model whose reward is −(a − 0.7)², value 0, transition the identity, π = N(0, 1):
    /// the best action is 0.7, whatever the state.
    struct Bowl;

    impl ImplicitModel for Bowl {
        fn encode(&self, obs: &Tensor) -> Tensor {
            obs.shallow_clone()
        }
        fn transition(&self, state: &Tensor, _: &Tensor) -> Tensor {
            state.shallow_clone()
        }
        fn reward(&self, _: &Tensor, action: &Tensor) -> Tensor {
            -(action - 0.7).square().squeeze_dim(-1)
        }
        fn value(&self, state: &Tensor) -> Tensor {
            state.select(1, 0).zeros_like()
        }
        fn policy_mean(&self, state: &Tensor) -> Tensor {
            state.narrow(1, 0, 1).zeros_like()
        }
        fn log_std(&self) -> Tensor {
            Tensor::zeros([1], (Kind::Float, tch::Device::Cpu))
        }
    }

    fn normal_noise(seed: u64) -> impl FnMut(usize) -> Vec<f32> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        move |n| (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
    }

    #[test]
    fn q_backup_finds_the_known_argmax_better_as_b_grows() {
        let obs = Tensor::ones([256, 2], (Kind::Float, tch::Device::Cpu));
        let mut errors = vec![];
        for b in [1, 2, 5, 20] {
            let params = TreeParams {
                depth: 1,
                branches: b,
                lambda: 0.95,
                delta: 1e-3,
                gamma: 0.99,
                backup: Backup::Q,
            };
            let plan = plan(&Bowl, &obs, &params, &mut normal_noise(b as u64));
            let error = f64::try_from((plan.actions - 0.7).abs().mean(Kind::Float)).unwrap();
            errors.push(error);
        }
        assert!(
            errors.windows(2).all(|w| w[1] < w[0]),
            "mean |a − 0.7| shrinks with b: {errors:?}"
        );
        assert!(errors[3] < 0.15, "{errors:?}");
    }

    #[test]
    fn one_branch_is_a_plain_sample_from_pi() {
        let obs = Tensor::ones([4, 2], (Kind::Float, tch::Device::Cpu));
        for backup in [Backup::Q, Backup::PiQ] {
            let params = TreeParams {
                depth: 3,
                branches: 1,
                lambda: 0.95,
                delta: 1e-3,
                gamma: 0.99,
                backup,
            };
            let planned = plan(&Bowl, &obs, &params, &mut normal_noise(9));
            // π = N(0, 1): a plain sample is the first normal draws themselves.
            let sample = normal_noise(9)(4);
            assert_eq!(values(&planned.actions), sample, "{backup:?}");
        }
    }

    #[test]
    fn expansion_is_batched_level_by_level() {
        let obs = Tensor::ones([3, 2], (Kind::Float, tch::Device::Cpu));
        let params = TreeParams {
            depth: 2,
            branches: 5,
            lambda: 0.95,
            delta: 1e-3,
            gamma: 0.99,
            backup: Backup::PiQ,
        };
        let mut calls = vec![];
        let mut noise = |n: usize| {
            calls.push(n);
            vec![0.0; n]
        };
        let levels = expand(&Bowl, &obs, &params, &mut noise);
        assert_eq!(
            calls,
            vec![3 * 5, 3 * 25],
            "one draw per level, for every node of the level"
        );
        assert_eq!(levels[1].rewards.size(), vec![15, 5]);
    }
}
