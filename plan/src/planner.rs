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
//!
//! The search runs on plain `f32` rows through [`ptn_model::implicit`]'s kernels; the tests
//! hold it to the same search written with libtorch.

use ptn_model::implicit::{ImplicitModel, Scratch};

/// The passes of the implicit model the search calls, over row-major `f32` rows.
pub trait Model {
    fn latent(&self) -> usize;
    fn log_std(&self) -> &[f32];
    /// `ŝ⁰` of `rows` normalised observations.
    fn encode(&self, obs: &[f32], rows: usize, states: &mut Vec<f32>, scratch: &mut Scratch);
    /// π's mean at `rows` abstract states.
    fn policy_mean(&self, states: &[f32], rows: usize, means: &mut Vec<f32>, scratch: &mut Scratch);
    /// `v̂` of `rows` abstract states.
    fn value(&self, states: &[f32], rows: usize, values: &mut Vec<f32>, scratch: &mut Scratch);
    /// Rewards and abstract states of each parent's `b` children, reached by `actions`.
    fn children(
        &self,
        parents: &[f32],
        b: usize,
        actions: &[f32],
        rewards: &mut Vec<f32>,
        states: &mut Vec<f32>,
        scratch: &mut Scratch,
    );
}

impl Model for ImplicitModel {
    fn latent(&self) -> usize {
        ImplicitModel::latent(self)
    }
    fn log_std(&self) -> &[f32] {
        ImplicitModel::log_std(self)
    }
    fn encode(&self, obs: &[f32], rows: usize, states: &mut Vec<f32>, scratch: &mut Scratch) {
        ImplicitModel::encode(self, obs, rows, states, scratch)
    }
    fn policy_mean(
        &self,
        states: &[f32],
        rows: usize,
        means: &mut Vec<f32>,
        scratch: &mut Scratch,
    ) {
        ImplicitModel::policy_mean(self, states, rows, means, scratch)
    }
    fn value(&self, states: &[f32], rows: usize, values: &mut Vec<f32>, scratch: &mut Scratch) {
        ImplicitModel::value(self, states, rows, values, scratch)
    }
    fn children(
        &self,
        parents: &[f32],
        b: usize,
        actions: &[f32],
        rewards: &mut Vec<f32>,
        states: &mut Vec<f32>,
        scratch: &mut Scratch,
    ) {
        ImplicitModel::children(self, parents, b, actions, rewards, states, scratch)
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

/// The children of one level's nodes: `nodes` parents × `b` children each, row-major.
#[derive(Default)]
pub struct Level {
    /// `[nodes, b, act_dim]` sampled actions.
    pub actions: Vec<f32>,
    /// `[nodes, b]` log π(â_j | parent).
    pub log_density: Vec<f32>,
    /// `[nodes, b]` r̂(parent, â_j).
    pub rewards: Vec<f32>,
    /// `[nodes, b]` v̂ of each child's abstract state.
    pub values: Vec<f32>,
}

/// The planner's answer for a batch of observations, row-major.
pub struct Plan {
    /// `[B, act_dim]` the chosen root branch's action.
    pub actions: Vec<f32>,
    /// `[B, b, act_dim]` the root branches' actions.
    pub root_actions: Vec<f32>,
    /// `[B, b]` their backed-up values.
    pub root_values: Vec<f32>,
}

/// A search's buffers, kept from call to call (a planning call then allocates only its
/// answer).
#[derive(Default)]
pub struct Search {
    levels: Vec<Level>,
    states: Vec<f32>,
    next_states: Vec<f32>,
    means: Vec<f32>,
    noise: Vec<f32>,
    q: Vec<f32>,
    child_values: Vec<f32>,
    scratch: Scratch,
}

impl Search {
    /// Expands the tree for `rows` normalised observations, filling the standard-normal noise
    /// of every sampled action from `noise` (called once per level, with every node's draws).
    pub fn expand(
        &mut self,
        model: &impl Model,
        obs: &[f32],
        rows: usize,
        params: &TreeParams,
        noise: &mut impl FnMut(&mut [f32]),
    ) -> &[Level] {
        let b = params.branches;
        let log_std = model.log_std();
        let act_dim = log_std.len();
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        let log_norm =
            log_std.iter().sum::<f32>() + 0.5 * act_dim as f32 * (2.0 * std::f32::consts::PI).ln();
        model.encode(obs, rows, &mut self.states, &mut self.scratch);
        self.levels.resize_with(params.depth, Level::default);
        let mut nodes = rows;
        for level in &mut self.levels {
            self.noise.resize(nodes * b * act_dim, 0.0);
            noise(&mut self.noise);
            model.policy_mean(&self.states, nodes, &mut self.means, &mut self.scratch);
            level.actions.clear();
            level.log_density.clear();
            for (mean, z_node) in self
                .means
                .chunks_exact(act_dim)
                .zip(self.noise.chunks_exact(b * act_dim))
            {
                for z in z_node.chunks_exact(act_dim) {
                    level
                        .actions
                        .extend(mean.iter().zip(z).zip(&std).map(|((m, z), s)| m + z * s));
                    level
                        .log_density
                        .push(-0.5 * z.iter().map(|z| z * z).sum::<f32>() - log_norm);
                }
            }
            model.children(
                &self.states,
                b,
                &level.actions,
                &mut level.rewards,
                &mut self.next_states,
                &mut self.scratch,
            );
            nodes *= b;
            model.value(
                &self.next_states,
                nodes,
                &mut level.values,
                &mut self.scratch,
            );
            std::mem::swap(&mut self.states, &mut self.next_states);
        }
        &self.levels
    }

    /// Plans for `rows` normalised observations: expand, back up, take each root's best
    /// branch.
    pub fn plan(
        &mut self,
        model: &impl Model,
        obs: &[f32],
        rows: usize,
        params: &TreeParams,
        noise: &mut impl FnMut(&mut [f32]),
    ) -> Plan {
        let act_dim = model.log_std().len();
        self.expand(model, obs, rows, params, noise);
        backup(&self.levels, params, &mut self.q, &mut self.child_values);
        let root_actions = self.levels[0].actions.clone();
        let mut actions = Vec::with_capacity(rows * act_dim);
        for (values, branches) in self
            .q
            .chunks_exact(params.branches)
            .zip(root_actions.chunks_exact(params.branches * act_dim))
        {
            let best = argmax(values);
            actions.extend_from_slice(&branches[best * act_dim..(best + 1) * act_dim]);
        }
        Plan {
            actions,
            root_actions,
            root_values: self.q.clone(),
        }
    }
}

/// The index of the largest value, the first of equals (NaN counts as largest, as
/// libtorch's argmax has it).
fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in values.iter().enumerate().skip(1) {
        if values[best].is_nan() {
            break;
        }
        if *v > values[best] || v.is_nan() {
            best = i;
        }
    }
    best
}

/// Backs the tree up to the root branches' values `[B, b]`, left in `q` (see the module
/// docs); `child_values` is scratch.
pub fn backup(
    levels: &[Level],
    params: &TreeParams,
    q: &mut Vec<f32>,
    child_values: &mut Vec<f32>,
) {
    let (gamma, lambda, delta) = (
        params.gamma as f32,
        params.lambda as f32,
        params.delta as f32,
    );
    let b = params.branches;
    // V of the deepest level's children: their own value estimate.
    child_values.clear();
    child_values.extend_from_slice(&levels.last().expect("depth ≥ 1").values);
    for (i, level) in levels.iter().enumerate().rev() {
        q.clear();
        q.extend(
            level
                .rewards
                .iter()
                .zip(child_values.iter())
                .map(|(r, v)| r + gamma * v),
        );
        if params.backup == Backup::PiQ {
            for (node, log_density) in q.chunks_exact_mut(b).zip(level.log_density.chunks_exact(b))
            {
                pi_q_values(node, log_density, delta);
            }
        }
        if i == 0 {
            return;
        }
        // These nodes are the children of the level above: V = (1−λ)·v̂ + λ·max_j Q_j.
        child_values.clear();
        child_values.extend(
            levels[i - 1]
                .values
                .iter()
                .zip(q.chunks_exact(b))
                .map(|(v, node)| {
                    (1.0 - lambda) * v
                        + lambda * node.iter().copied().fold(f32::NEG_INFINITY, f32::max)
                }),
        );
    }
}

/// π-Q-backup's values of one node's children, in place: `q` becomes `√((q + shift)·π)`, the
/// shift `|min q| + δ` when some `q` is not positive (Eq. 7 and its footnote). Table 1's π-Q
/// reading uses it too, so the table measures the planner's own rule.
pub fn pi_q_values(q: &mut [f32], log_density: &[f32], delta: f32) {
    let min = q.iter().copied().fold(f32::INFINITY, f32::min);
    let shift = if min <= 0.0 { min.abs() + delta } else { 0.0 };
    // √(q·π) as exp(½(ln q + ln π)), which stays finite for tiny densities.
    for (q, ld) in q.iter_mut().zip(log_density) {
        *q = (((*q + shift).ln() + ld) * 0.5).exp();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn close(a: &[f32], b: &[f32], tolerance: f32) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= tolerance * (1.0 + y.abs()))
    }

    fn backed_up(levels: &[Level], params: &TreeParams) -> Vec<f32> {
        let (mut q, mut scratch) = (vec![], vec![]);
        backup(levels, params, &mut q, &mut scratch);
        q
    }

    /// One observation, b = 2, d = 2: root children A, B; A's children A1, A2; B's B1, B2.
    fn tree(ld: [f32; 2]) -> Vec<Level> {
        vec![
            Level {
                actions: vec![0.0; 2],
                log_density: ld.to_vec(),
                rewards: vec![1.0, 2.0], // r̂(root, A), r̂(root, B)
                values: vec![10.0, 4.0], // v̂(A), v̂(B)
            },
            Level {
                actions: vec![0.0; 4],
                log_density: vec![ld[0], ld[1], ld[0], ld[1]],
                rewards: vec![0.0, 1.0, 3.0, -1.0], // A1, A2, B1, B2
                values: vec![2.0, 1.0, 6.0, 0.0],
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
        let q = backed_up(&tree([0.0, 0.0]), &params(Backup::Q, 0.5));
        assert!(close(&q, &[3.875, 4.5], 1e-6), "{q:?}");
        // λ = 0: the leaves do not matter, V = v̂: Q(A) = 1 + 5 = 6, Q(B) = 2 + 2 = 4.
        let q = backed_up(&tree([0.0, 0.0]), &params(Backup::Q, 0.0));
        assert!(close(&q, &[6.0, 4.0], 1e-6), "{q:?}");
        // λ = 1: V = max Q below: V(A) = 1.5, V(B) = 6 → Q(A) = 1.75, Q(B) = 5.
        let q = backed_up(&tree([0.0, 0.0]), &params(Backup::Q, 1.0));
        assert!(close(&q, &[1.75, 5.0], 1e-6), "{q:?}");
    }

    #[test]
    fn pi_q_values_without_a_shift_are_the_root_of_q_times_pi() {
        let mut q = [2.0f32, 8.0];
        pi_q_values(&mut q, &[0.5f32.ln(); 2], 1e-3);
        assert!(close(&q, &[1.0, 2.0], 1e-6), "{q:?}");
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
        let q = backed_up(&tree(ld), &params(Backup::PiQ, 0.5));
        assert!(close(&q, &[1.35587, 0.93154], 1e-5), "{q:?}");
    }

    #[test]
    fn argmax_takes_the_first_largest_and_nan_as_libtorch_does() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, 2.0]), 1);
        assert_eq!(argmax(&[5.0]), 0);
        assert_eq!(argmax(&[1.0, f32::NAN, 9.0]), 1);
    }

    /// A model whose reward is −(a − 0.7)², value 0, transition the identity, π = N(0, 1):
    /// the best action is 0.7, whatever the state.
    struct Bowl;

    impl Model for Bowl {
        fn latent(&self) -> usize {
            2
        }
        fn log_std(&self) -> &[f32] {
            &[0.0]
        }
        fn encode(&self, obs: &[f32], _: usize, states: &mut Vec<f32>, _: &mut Scratch) {
            states.clear();
            states.extend_from_slice(obs);
        }
        fn policy_mean(&self, _: &[f32], rows: usize, means: &mut Vec<f32>, _: &mut Scratch) {
            means.clear();
            means.resize(rows, 0.0);
        }
        fn value(&self, _: &[f32], rows: usize, values: &mut Vec<f32>, _: &mut Scratch) {
            values.clear();
            values.resize(rows, 0.0);
        }
        fn children(
            &self,
            parents: &[f32],
            b: usize,
            actions: &[f32],
            rewards: &mut Vec<f32>,
            states: &mut Vec<f32>,
            _: &mut Scratch,
        ) {
            rewards.clear();
            rewards.extend(actions.iter().map(|a| -(a - 0.7) * (a - 0.7)));
            states.clear();
            for parent in parents.chunks_exact(2) {
                for _ in 0..b {
                    states.extend_from_slice(parent);
                }
            }
        }
    }

    fn normal_noise(seed: u64) -> impl FnMut(&mut [f32]) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        move |z| {
            z.iter_mut()
                .for_each(|z| *z = StandardNormal.sample(&mut rng))
        }
    }

    #[test]
    fn q_backup_finds_the_known_argmax_better_as_b_grows() {
        let obs = vec![1.0; 256 * 2];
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
            let plan =
                Search::default().plan(&Bowl, &obs, 256, &params, &mut normal_noise(b as u64));
            errors.push(plan.actions.iter().map(|a| (a - 0.7).abs()).sum::<f32>() / 256.0);
        }
        assert!(
            errors.windows(2).all(|w| w[1] < w[0]),
            "mean |a − 0.7| shrinks with b: {errors:?}"
        );
        assert!(errors[3] < 0.15, "{errors:?}");
    }

    #[test]
    fn one_branch_is_a_plain_sample_from_pi() {
        let obs = vec![1.0; 4 * 2];
        for backup in [Backup::Q, Backup::PiQ] {
            let params = TreeParams {
                depth: 3,
                branches: 1,
                lambda: 0.95,
                delta: 1e-3,
                gamma: 0.99,
                backup,
            };
            let planned = Search::default().plan(&Bowl, &obs, 4, &params, &mut normal_noise(9));
            // π = N(0, 1): a plain sample is the first normal draws themselves.
            let mut sample = vec![0.0; 4];
            normal_noise(9)(&mut sample);
            assert_eq!(planned.actions, sample, "{backup:?}");
        }
    }

    #[test]
    fn expansion_is_batched_level_by_level() {
        let obs = vec![1.0; 3 * 2];
        let params = TreeParams {
            depth: 2,
            branches: 5,
            lambda: 0.95,
            delta: 1e-3,
            gamma: 0.99,
            backup: Backup::PiQ,
        };
        let mut calls = vec![];
        let mut noise = |z: &mut [f32]| {
            calls.push(z.len());
            z.fill(0.0);
        };
        let mut search = Search::default();
        let levels = search.expand(&Bowl, &obs, 3, &params, &mut noise);
        assert_eq!(levels[1].rewards.len(), 15 * 5);
        assert_eq!(
            calls,
            vec![3 * 5, 3 * 25],
            "one draw per level, for every node of the level"
        );
    }

    /// The search as libtorch states it, level by level over `TreeNet`'s autograd-free
    /// forward passes: the reference the plain-Rust search is held to.
    mod libtorch {
        use super::super::{Backup, TreeParams};
        use ptn_model::networks::TreeNet;
        use tch::{Kind, Tensor};

        pub fn plan(
            net: &TreeNet,
            obs: &Tensor,
            params: &TreeParams,
            noise: &mut impl FnMut(&mut [f32]),
        ) -> (Tensor, Tensor) {
            tch::no_grad(|| {
                let b = params.branches as i64;
                let log_std = net.log_std();
                let act_dim = log_std.size()[0];
                let log_norm = log_std.sum(Kind::Float)
                    + 0.5 * act_dim as f64 * (2.0 * std::f64::consts::PI).ln();
                let mut states = net.encode(obs);
                let mut levels = vec![];
                for _ in 0..params.depth {
                    let (nodes, latent) = (states.size()[0], states.size()[1]);
                    let mut z = vec![0.0f32; (nodes * b * act_dim) as usize];
                    noise(&mut z);
                    let z = Tensor::from_slice(&z).view([nodes, b, act_dim]);
                    let actions = net.policy_mean(&states).unsqueeze(1) + &z * log_std.exp();
                    let log_density =
                        z.square()
                            .sum_dim_intlist([-1].as_slice(), false, Kind::Float)
                            * -0.5
                            - &log_norm;
                    let parents = states
                        .unsqueeze(1)
                        .expand([nodes, b, latent], false)
                        .reshape([nodes * b, latent]);
                    let flat = actions.reshape([nodes * b, act_dim]);
                    let rewards = net.reward(&parents, &flat).view([nodes, b]);
                    states = net.transition(&parents, &flat);
                    let values = net.value(&states).view([nodes, b]);
                    levels.push((actions, log_density, rewards, values));
                }
                let mut child_values = levels.last().unwrap().3.shallow_clone();
                for i in (0..levels.len()).rev() {
                    let (_, log_density, rewards, _) = &levels[i];
                    let mut q = rewards + &child_values * params.gamma;
                    if params.backup == Backup::PiQ {
                        let min = q.amin([-1].as_slice(), true);
                        let shift = (min.abs() + params.delta) * min.le(0.0).to_kind(Kind::Float);
                        q = (((q + shift).log() + log_density) * 0.5).exp();
                    }
                    if i == 0 {
                        return (levels[0].0.shallow_clone(), q);
                    }
                    let own = &levels[i - 1].3;
                    let best = q.amax([-1].as_slice(), false).view(own.size().as_slice());
                    child_values = own * (1.0 - params.lambda) + best * params.lambda;
                }
                unreachable!("the loop returns at the root")
            })
        }
    }

    fn values(t: &tch::Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.contiguous().view([-1])).unwrap()
    }

    #[test]
    fn the_plain_search_equals_libtorchs_on_random_trees() {
        use ptn_model::implicit::ImplicitModel;
        use ptn_model::networks::TreeNet;
        use tch::{Device, Kind, Tensor, nn};
        tch::manual_seed(11);
        for (obs_dim, act_dim, rows, depth, branches, backup) in [
            (11, 3, 1, 2, 5, Backup::PiQ),
            (11, 3, 1, 2, 5, Backup::Q),
            (17, 6, 4, 3, 3, Backup::PiQ),
            (8, 2, 2, 1, 7, Backup::Q),
            (27, 8, 3, 2, 1, Backup::PiQ),
        ] {
            let vs = nn::VarStore::new(Device::Cpu);
            let net = TreeNet::new(&vs.root(), obs_dim, act_dim, 64, 32);
            // A log-std away from zero, so that σ and the densities take part.
            tch::no_grad(|| {
                let _ = net.log_std().shallow_clone().uniform_(-1.0, 0.5);
            });
            let model = ImplicitModel::from_vars(&vs).unwrap();
            let obs =
                Tensor::randn([rows as i64, obs_dim as i64], (Kind::Float, Device::Cpu)) * 2.0;
            let params = TreeParams {
                depth,
                branches,
                lambda: 0.95,
                delta: 1e-3,
                gamma: 0.99,
                backup,
            };
            let (want_actions, want_values) =
                libtorch::plan(&net, &obs, &params, &mut normal_noise(5));
            let plan =
                Search::default().plan(&model, &values(&obs), rows, &params, &mut normal_noise(5));
            let case = format!("{obs_dim}/{act_dim} rows {rows} d {depth} b {branches} {backup:?}");
            assert!(
                close(&plan.root_actions, &values(&want_actions), 1e-5),
                "{case}: root actions"
            );
            assert!(
                close(&plan.root_values, &values(&want_values), 1e-5),
                "{case}: {:?} vs {:?}",
                plan.root_values,
                values(&want_values)
            );
            // Each row acts with the branch libtorch's values rank first.
            let want_values = values(&want_values);
            for (row, action) in plan.actions.chunks_exact(act_dim).enumerate() {
                let best = argmax(&want_values[row * branches..(row + 1) * branches]);
                let start = (row * branches + best) * act_dim;
                assert_eq!(
                    action,
                    &plan.root_actions[start..start + act_dim],
                    "{case}: row {row}"
                );
            }
        }
    }
}
