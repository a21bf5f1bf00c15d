//! The behaviour policy's mean in plain Rust, for the collector. At the one to a few rows a
//! step it acts on, libtorch's cost per operation (a dozen small ops a step) outweighs the
//! arithmetic; the same layers as [`crate::networks`] here take a fraction of that. The learner
//! and the planner keep using libtorch; a test holds both paths to the same outputs.

use anyhow::{Context, Result};
use tch::nn::VarStore;

use crate::config::Algo;

enum Stage {
    /// `y = x·W + b` with W stored input-major (`[inputs][outputs]`), so that each input adds
    /// a scaled row to the outputs: independent lanes the compiler vectorises.
    Linear {
        weights: Vec<f32>,
        bias: Vec<f32>,
        inputs: usize,
    },
    Tanh,
    /// Rows scaled to unit length (the abstract state's projection), norm clamped at 1e-6.
    UnitLength,
}

pub struct PolicyMean {
    stages: Vec<Stage>,
    /// Activations in and out of the stage being run, kept between calls (no per-step
    /// allocation).
    current: Vec<f32>,
    next: Vec<f32>,
}

impl PolicyMean {
    /// Reads the policy's layers out of a network's variables (names as `crate::networks`
    /// gives them).
    pub fn from_vars(vs: &VarStore, algo: Algo) -> Result<PolicyMean> {
        let vars = vs.variables();
        let linear = |name: &str| -> Result<Stage> {
            let weight = vars
                .get(&format!("{name}.weight"))
                .with_context(|| format!("no {name}.weight in the network"))?;
            let bias = vars
                .get(&format!("{name}.bias"))
                .with_context(|| format!("no {name}.bias in the network"))?;
            let inputs = weight.size()[1] as usize;
            Ok(Stage::Linear {
                weights: Vec::try_from(weight.detach().transpose(0, 1).contiguous().view([-1]))?,
                bias: Vec::try_from(bias.detach().view([-1]))?,
                inputs,
            })
        };
        let stages = match algo {
            Algo::Ppo => vec![
                linear("actor.0")?,
                Stage::Tanh,
                linear("actor.1")?,
                Stage::Tanh,
                linear("actor.2")?,
                Stage::Tanh,
                linear("actor.out")?,
            ],
            Algo::Ppn | Algo::Ptn => vec![
                linear("encoder.0")?,
                Stage::Tanh,
                linear("encoder.1")?,
                Stage::Tanh,
                Stage::UnitLength,
                linear("policy.hidden")?,
                Stage::Tanh,
                linear("policy.out")?,
            ],
        };
        Ok(PolicyMean {
            stages,
            current: Vec::new(),
            next: Vec::new(),
        })
    }

    /// The means of `rows` observations (`x` row-major), row-major.
    pub fn forward(&mut self, x: &[f32], rows: usize) -> &[f32] {
        self.current.clear();
        self.current.extend_from_slice(x);
        let mut width = x.len() / rows.max(1);
        for stage in &self.stages {
            match stage {
                Stage::Linear {
                    weights,
                    bias,
                    inputs,
                } => {
                    debug_assert_eq!(*inputs, width);
                    let outputs = bias.len();
                    self.next.clear();
                    for row in self.current.chunks_exact(width) {
                        let start = self.next.len();
                        self.next.extend_from_slice(bias);
                        let y = &mut self.next[start..];
                        for (xi, w_row) in row.iter().zip(weights.chunks_exact(outputs)) {
                            for (yo, w) in y.iter_mut().zip(w_row) {
                                *yo += xi * w;
                            }
                        }
                    }
                    std::mem::swap(&mut self.current, &mut self.next);
                    width = outputs;
                }
                Stage::Tanh => crate::kernels::tanh_in_place(&mut self.current),
                Stage::UnitLength => {
                    for row in self.current.chunks_exact_mut(width) {
                        crate::kernels::unit_row(row);
                    }
                }
            }
        }
        &self.current
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::networks::Model;
    use tch::{Device, Tensor};

    #[test]
    fn matches_the_libtorch_policy_of_every_architecture() {
        tch::manual_seed(3);
        for algo in [Algo::Ppo, Algo::Ptn] {
            let vs = VarStore::new(Device::Cpu);
            let model = Model::new(&vs.root(), algo, 11, 3, 128, 128);
            let mut fast = PolicyMean::from_vars(&vs, algo).unwrap();
            for rows in [1, 4] {
                let x = Tensor::randn([rows as i64, 11], (tch::Kind::Float, Device::Cpu)) * 3.0;
                let want: Vec<f32> =
                    Vec::try_from(tch::no_grad(|| model.policy_mean(&x)).view([-1])).unwrap();
                let got = fast
                    .forward(&Vec::<f32>::try_from(x.view([-1])).unwrap(), rows)
                    .to_vec();
                assert_eq!(got.len(), want.len());
                for (g, w) in got.iter().zip(&want) {
                    assert!(
                        (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                        "{algo}: {g} vs {w}"
                    );
                }
            }
        }
    }
}
