//! The implicit model's forward passes ([`crate::networks::TreeNet`]: encoder, transition,
//! reward, value and policy heads) in plain Rust, for decision-time planning. A tree of
//! d = 2, b = 5 is a few dozen small matrix products; through libtorch each costs more in
//! per-operation overhead than in arithmetic, here each is one GEMM call over every node of
//! a tree level at once, into buffers kept between calls. A test holds every pass to
//! libtorch's.

use anyhow::{Result, ensure};
use tch::nn::VarStore;

use crate::kernels::{Dense, tanh_in_place, unit_row};

/// The weights of a PTN/PPN network, read out of its variables.
pub struct ImplicitModel {
    encoder: [Dense; 2],
    transition: [Dense; 2],
    policy: [Dense; 2],
    value: [Dense; 2],
    reward: [Dense; 2],
    log_std: Vec<f32>,
    latent: usize,
    act_dim: usize,
}

/// Intermediate activations, reused from call to call.
#[derive(Default)]
pub struct Scratch {
    hidden: Vec<f32>,
    parents: Vec<f32>,
}

impl ImplicitModel {
    pub fn from_vars(vs: &VarStore) -> Result<ImplicitModel> {
        let vars = vs.variables();
        let dense = |name: &str| Dense::from_vars(&vars, name);
        let pair = |name: &str| -> Result<[Dense; 2]> {
            Ok([dense(&format!("{name}.0"))?, dense(&format!("{name}.1"))?])
        };
        let head = |name: &str| -> Result<[Dense; 2]> {
            Ok([
                dense(&format!("{name}.hidden"))?,
                dense(&format!("{name}.out"))?,
            ])
        };
        let log_std: Vec<f32> = Vec::try_from(
            vars.get("log_std")
                .ok_or_else(|| anyhow::anyhow!("no log_std in the network"))?
                .detach()
                .contiguous(),
        )?;
        let model = ImplicitModel {
            encoder: pair("encoder")?,
            transition: pair("transition")?,
            policy: head("policy")?,
            value: head("value")?,
            reward: head("reward")?,
            latent: 0,
            act_dim: log_std.len(),
            log_std,
        };
        let latent = model.encoder[1].outputs();
        let (a, l) = (model.act_dim, latent);
        ensure!(
            model
                .transition
                .iter()
                .all(|t| t.inputs() == l + a && t.outputs() == l)
                && model.reward[0].inputs() == l + a
                && model.value[0].inputs() == l
                && model.policy[0].inputs() == l
                && model.policy[1].outputs() == a
                && model.value[1].outputs() == 1
                && model.reward[1].outputs() == 1,
            "the network's layers do not fit together as a tree network"
        );
        Ok(ImplicitModel { latent, ..model })
    }

    pub fn latent(&self) -> usize {
        self.latent
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn log_std(&self) -> &[f32] {
        &self.log_std
    }

    /// `ŝ⁰ = f_enc(x)` of `rows` normalised observations, into `states`.
    pub fn encode(&self, obs: &[f32], rows: usize, states: &mut Vec<f32>, scratch: &mut Scratch) {
        self.encoder[0].forward(obs, rows, &mut scratch.hidden);
        tanh_in_place(&mut scratch.hidden);
        self.encoder[1].forward(&scratch.hidden, rows, states);
        tanh_in_place(states);
        states.chunks_exact_mut(self.latent).for_each(|row| {
            unit_row(row);
        });
    }

    /// The policy's mean at `rows` abstract states, into `means`.
    pub fn policy_mean(
        &self,
        states: &[f32],
        rows: usize,
        means: &mut Vec<f32>,
        scratch: &mut Scratch,
    ) {
        head(&self.policy, states, rows, means, &mut scratch.hidden);
    }

    /// `v̂(ŝ)` of `rows` abstract states, into `values`.
    pub fn value(&self, states: &[f32], rows: usize, values: &mut Vec<f32>, scratch: &mut Scratch) {
        head(&self.value, states, rows, values, &mut scratch.hidden);
    }

    /// The children of `nodes` parent states, `b` each, reached by `actions`
    /// (`[nodes × b, act_dim]`): their rewards `r̂(ŝ, â)` and abstract states `f_tr(ŝ, â)`.
    /// The layers fed `[ŝ | â]` multiply each parent's `ŝ` once for all its children.
    pub fn children(
        &self,
        parents: &[f32],
        b: usize,
        actions: &[f32],
        rewards: &mut Vec<f32>,
        states: &mut Vec<f32>,
        scratch: &mut Scratch,
    ) {
        let (l, a) = (self.latent, self.act_dim);
        let nodes = parents.len() / l;
        let children = nodes * b;
        // r̂ = out(tanh(hidden([ŝ | â]))).
        let [hidden, out] = &self.reward;
        parent_part(
            hidden,
            parents,
            l,
            b,
            &mut scratch.parents,
            &mut scratch.hidden,
        );
        hidden.accumulate(actions, l..l + a, &mut scratch.hidden);
        tanh_in_place(&mut scratch.hidden);
        out.forward(&scratch.hidden, children, rewards);
        // ŝ₁ = ŝ + tanh(W₀[ŝ | â] + c₀), ŝ₂ = ŝ₁ + tanh(W₁[ŝ₁ | â] + c₁), ŝ' = ŝ₂/‖ŝ₂‖.
        let [first, second] = &self.transition;
        parent_part(
            first,
            parents,
            l,
            b,
            &mut scratch.parents,
            &mut scratch.hidden,
        );
        first.accumulate(actions, l..l + a, &mut scratch.hidden);
        tanh_in_place(&mut scratch.hidden);
        states.clear();
        for (parent, rows) in parents
            .chunks_exact(l)
            .zip(scratch.hidden.chunks_exact(b * l))
        {
            for row in rows.chunks_exact(l) {
                states.extend(parent.iter().zip(row).map(|(s, t)| s + t));
            }
        }
        second.bias_rows(children, &mut scratch.hidden);
        second.accumulate(states, 0..l, &mut scratch.hidden);
        second.accumulate(actions, l..l + a, &mut scratch.hidden);
        tanh_in_place(&mut scratch.hidden);
        for (s, t) in states.iter_mut().zip(&scratch.hidden) {
            *s += t;
        }
        states.chunks_exact_mut(l).for_each(|row| {
            unit_row(row);
        });
    }
}

/// `out(tanh(hidden(x)))`.
fn head(layers: &[Dense; 2], x: &[f32], rows: usize, y: &mut Vec<f32>, hidden: &mut Vec<f32>) {
    layers[0].forward(x, rows, hidden);
    tanh_in_place(hidden);
    layers[1].forward(hidden, rows, y);
}

/// `W[:, ..latent]·ŝ + c` of each parent (its first `latent` inputs), repeated for each of
/// its `b` children, into `y`.
fn parent_part(
    layer: &Dense,
    parents: &[f32],
    latent: usize,
    b: usize,
    product: &mut Vec<f32>,
    y: &mut Vec<f32>,
) {
    layer.bias_rows(parents.len() / latent, product);
    layer.accumulate(parents, 0..latent, product);
    y.clear();
    for row in product.chunks_exact(layer.outputs()) {
        for _ in 0..b {
            y.extend_from_slice(row);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::networks::TreeNet;
    use tch::{Device, Kind, Tensor};

    fn values(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.contiguous().view([-1])).unwrap()
    }

    fn assert_close(got: &[f32], want: &Tensor, what: &str) {
        let want = values(want);
        assert_eq!(got.len(), want.len(), "{what}: length");
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                "{what}: {g} vs {w}"
            );
        }
    }

    #[test]
    fn every_pass_matches_libtorchs_tree_network() {
        tch::manual_seed(7);
        let (obs_dim, act_dim, b) = (11, 3, 4);
        let vs = VarStore::new(Device::Cpu);
        let net = TreeNet::new(&vs.root(), obs_dim, act_dim, 128, 96);
        let model = ImplicitModel::from_vars(&vs).unwrap();
        assert_eq!((model.latent(), model.act_dim()), (96, act_dim));
        let mut scratch = Scratch::default();
        for rows in [1usize, 3, 16] {
            let obs =
                Tensor::randn([rows as i64, obs_dim as i64], (Kind::Float, Device::Cpu)) * 3.0;
            let (mut states, mut out, mut next) = (vec![], vec![], vec![]);
            model.encode(&values(&obs), rows, &mut states, &mut scratch);
            let want_states = tch::no_grad(|| net.encode(&obs));
            assert_close(&states, &want_states, "encode");
            model.policy_mean(&states, rows, &mut out, &mut scratch);
            assert_close(
                &out,
                &tch::no_grad(|| net.policy_mean(&want_states)),
                "policy mean",
            );
            model.value(&states, rows, &mut out, &mut scratch);
            assert_close(&out, &tch::no_grad(|| net.value(&want_states)), "value");
            let actions = Tensor::randn(
                [(rows * b) as i64, act_dim as i64],
                (Kind::Float, Device::Cpu),
            );
            model.children(
                &states,
                b,
                &values(&actions),
                &mut out,
                &mut next,
                &mut scratch,
            );
            let parents = want_states.repeat_interleave_self_int(b as i64, 0, None);
            assert_close(
                &out,
                &tch::no_grad(|| net.reward(&parents, &actions)),
                "reward",
            );
            assert_close(
                &next,
                &tch::no_grad(|| net.transition(&parents, &actions)),
                "transition",
            );
        }
    }

    #[test]
    fn a_network_without_the_tree_layers_is_refused() {
        let vs = VarStore::new(Device::Cpu);
        let _ = crate::networks::PpoNet::new(&vs.root(), 11, 3, 64);
        let err = ImplicitModel::from_vars(&vs)
            .err()
            .expect("PPO has no transition model");
        assert!(format!("{err:#}").contains("encoder.0.weight"), "{err:#}");
    }
}
