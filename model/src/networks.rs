//! The networks (§4.1). PTN and PPN share one architecture — encoder, transition module and
//! heads around an abstract state on the unit sphere; PPO is a separate actor and critic.
//! All policies are Gaussians with a state-independent log-std.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::Algo;

/// Normalises each row of `x` to unit length (TreeQN's projection of the abstract state).
fn unit_length(x: &Tensor) -> Tensor {
    let norm = x
        .norm_scalaropt_dim(2, [-1].as_slice(), true)
        .clamp_min(1e-6);
    x / norm
}

/// Two-layer head: `out(tanh(hidden(x)))`.
#[derive(Debug)]
struct Head {
    hidden: nn::Linear,
    out: nn::Linear,
}

impl Head {
    fn new(p: &nn::Path, input: usize, hidden: usize, output: usize) -> Head {
        Head {
            hidden: nn::linear(
                p / "hidden",
                input as i64,
                hidden as i64,
                Default::default(),
            ),
            out: nn::linear(p / "out", hidden as i64, output as i64, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.out.forward(&self.hidden.forward(x).tanh())
    }
}

/// PTN/PPN's network: `ŝ⁰ = f_enc(x)`, `ŝ' = f_tr(ŝ, a)`, and heads for the policy mean,
/// the value `v̂(ŝ)` and the reward `r̂(ŝ, a)`.
#[derive(Debug)]
pub struct TreeNet {
    encoder: [nn::Linear; 2],
    transition: [nn::Linear; 2],
    policy: Head,
    value: Head,
    reward: Head,
    log_std: Tensor,
}

impl TreeNet {
    pub fn new(
        p: &nn::Path,
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        latent: usize,
    ) -> TreeNet {
        let (o, a, h, l) = (obs_dim as i64, act_dim as i64, hidden as i64, latent as i64);
        let enc = p / "encoder";
        let tr = p / "transition";
        TreeNet {
            encoder: [
                nn::linear(&enc / "0", o, h, Default::default()),
                nn::linear(&enc / "1", h, l, Default::default()),
            ],
            transition: [
                nn::linear(&tr / "0", l + a, l, Default::default()),
                nn::linear(&tr / "1", l + a, l, Default::default()),
            ],
            policy: Head::new(&(p / "policy"), latent, hidden, act_dim),
            value: Head::new(&(p / "value"), latent, hidden, 1),
            reward: Head::new(&(p / "reward"), latent + act_dim, hidden, 1),
            log_std: p.zeros("log_std", &[a]),
        }
    }

    /// Abstract state of raw (normalised) observations, on the unit sphere.
    pub fn encode(&self, obs: &Tensor) -> Tensor {
        let h = self.encoder[0].forward(obs).tanh();
        unit_length(&self.encoder[1].forward(&h).tanh())
    }

    /// Next abstract state: two residual tanh layers fed the action, then the unit projection.
    pub fn transition(&self, state: &Tensor, action: &Tensor) -> Tensor {
        let mut s = state.shallow_clone();
        for layer in &self.transition {
            s = &s + layer.forward(&Tensor::cat(&[&s, action], -1)).tanh();
        }
        unit_length(&s)
    }

    pub fn policy_mean(&self, state: &Tensor) -> Tensor {
        self.policy.forward(state)
    }

    /// `v̂(ŝ)`, shape `[B]`.
    pub fn value(&self, state: &Tensor) -> Tensor {
        self.value.forward(state).squeeze_dim(-1)
    }

    /// `r̂(ŝ, a)`, shape `[B]`.
    pub fn reward(&self, state: &Tensor, action: &Tensor) -> Tensor {
        self.reward
            .forward(&Tensor::cat(&[state, action], -1))
            .squeeze_dim(-1)
    }

    pub fn log_std(&self) -> &Tensor {
        &self.log_std
    }
}

/// PPO's separate actor and critic, 3×128 tanh each (no orthogonal init, as in the paper).
#[derive(Debug)]
pub struct PpoNet {
    actor: nn::Sequential,
    critic: nn::Sequential,
    log_std: Tensor,
}

fn mlp(p: &nn::Path, input: usize, hidden: usize, output: usize) -> nn::Sequential {
    let (i, h, o) = (input as i64, hidden as i64, output as i64);
    nn::seq()
        .add(nn::linear(p / "0", i, h, Default::default()))
        .add_fn(|x| x.tanh())
        .add(nn::linear(p / "1", h, h, Default::default()))
        .add_fn(|x| x.tanh())
        .add(nn::linear(p / "2", h, h, Default::default()))
        .add_fn(|x| x.tanh())
        .add(nn::linear(p / "out", h, o, Default::default()))
}

impl PpoNet {
    pub fn new(p: &nn::Path, obs_dim: usize, act_dim: usize, hidden: usize) -> PpoNet {
        PpoNet {
            actor: mlp(&(p / "actor"), obs_dim, hidden, act_dim),
            critic: mlp(&(p / "critic"), obs_dim, hidden, 1),
            log_std: p.zeros("log_std", &[act_dim as i64]),
        }
    }

    pub fn policy_mean(&self, obs: &Tensor) -> Tensor {
        self.actor.forward(obs)
    }

    pub fn value(&self, obs: &Tensor) -> Tensor {
        self.critic.forward(obs).squeeze_dim(-1)
    }

    pub fn log_std(&self) -> &Tensor {
        &self.log_std
    }
}

/// The network of a run, by algorithm.
#[derive(Debug)]
pub enum Model {
    Ppo(PpoNet),
    Tree(TreeNet),
}

impl Model {
    pub fn new(
        p: &nn::Path,
        algo: Algo,
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        latent: usize,
    ) -> Model {
        match algo {
            Algo::Ppo => Model::Ppo(PpoNet::new(p, obs_dim, act_dim, hidden)),
            Algo::Ppn | Algo::Ptn => Model::Tree(TreeNet::new(p, obs_dim, act_dim, hidden, latent)),
        }
    }

    /// The model-free policy's mean for observations.
    pub fn policy_mean(&self, obs: &Tensor) -> Tensor {
        match self {
            Model::Ppo(net) => net.policy_mean(obs),
            Model::Tree(net) => net.policy_mean(&net.encode(obs)),
        }
    }

    /// The value estimate (depth 0) of observations.
    pub fn value(&self, obs: &Tensor) -> Tensor {
        match self {
            Model::Ppo(net) => net.value(obs),
            Model::Tree(net) => net.value(&net.encode(obs)),
        }
    }

    pub fn log_std(&self) -> &Tensor {
        match self {
            Model::Ppo(net) => net.log_std(),
            Model::Tree(net) => net.log_std(),
        }
    }
}

/// `log N(a; mean, exp(log_std))` summed over action dimensions, shape `[B]`.
pub fn gaussian_log_prob(action: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let z = (action - mean) * (-log_std).exp();
    let dims = mean.size().last().copied().unwrap_or(1) as f64;
    let constant = log_std.sum(Kind::Float) + 0.5 * dims * (2.0 * std::f64::consts::PI).ln();
    z.square()
        .sum_dim_intlist([-1].as_slice(), false, Kind::Float)
        * -0.5
        - constant
}

/// Entropy of the state-independent Gaussian (a scalar).
pub fn gaussian_entropy(log_std: &Tensor) -> Tensor {
    (log_std + 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()).sum(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn abstract_states_stay_on_the_unit_sphere() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TreeNet::new(&vs.root(), 5, 2, 16, 8);
        let obs = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let s0 = net.encode(&obs);
        let s1 = net.transition(&s0, &Tensor::randn([4, 2], (Kind::Float, Device::Cpu)));
        for s in [s0, s1] {
            assert_eq!(s.size(), vec![4, 8]);
            let norms = s.norm_scalaropt_dim(2, [-1].as_slice(), false);
            let err = f64::try_from((norms - 1.0).abs().max()).unwrap();
            assert!(err < 1e-5, "norm error {err}");
        }
        assert_eq!(
            net.reward(
                &net.encode(&obs),
                &Tensor::zeros([4, 2], (Kind::Float, Device::Cpu))
            )
            .size(),
            vec![4]
        );
    }

    #[test]
    fn gaussian_log_prob_matches_the_closed_form() {
        let a = Tensor::from_slice(&[0.5f32, -1.0]).view([1, 2]);
        let mean = Tensor::from_slice(&[0.0f32, 0.0]).view([1, 2]);
        let log_std = Tensor::from_slice(&[0.0f32, (2.0f32).ln()]);
        let got = f64::try_from(gaussian_log_prob(&a, &mean, &log_std).squeeze()).unwrap();
        let ln2pi = (2.0 * std::f64::consts::PI).ln();
        let expected = (-0.125 - 0.5 * ln2pi) + (-0.5 * 0.25 - 2f64.ln() - 0.5 * ln2pi);
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
    }
}
