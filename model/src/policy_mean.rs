//! The behaviour policy's mean in plain Rust, for the collector and the test policies. At the
//! one to a few dozen rows a call acts on, libtorch's cost per operation (a dozen small ops a
//! call) outweighs the arithmetic; the same layers as [`crate::networks`] here, each one GEMM
//! call, take a fraction of that. The learner keeps using libtorch; a test holds both paths
//! to the same outputs.

use anyhow::Result;
use tch::nn::VarStore;

use crate::config::Algo;
use crate::kernels::{Dense, tanh_in_place, unit_row};

enum Stage {
    Linear(Dense),
    Tanh,
    /// Rows scaled to unit length (the abstract state's projection), norm clamped at 1e-6.
    UnitLength,
}

pub struct PolicyMean {
    stages: Vec<Stage>,
}

/// Activations in and out of the stage being run, kept by the caller between calls (no
/// per-call allocation).
#[derive(Default)]
pub struct Activations {
    current: Vec<f32>,
    next: Vec<f32>,
}

impl PolicyMean {
    /// Reads the policy's layers out of a network's variables (names as `crate::networks`
    /// gives them).
    pub fn from_vars(vs: &VarStore, algo: Algo) -> Result<PolicyMean> {
        let vars = vs.variables();
        let linear =
            |name: &str| Ok::<_, anyhow::Error>(Stage::Linear(Dense::from_vars(&vars, name)?));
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
        Ok(PolicyMean { stages })
    }

    /// The means of `rows` observations (`x` row-major), row-major.
    pub fn forward<'a>(&self, x: &[f32], rows: usize, buffers: &'a mut Activations) -> &'a [f32] {
        let Activations { current, next } = buffers;
        current.clear();
        current.extend_from_slice(x);
        let mut width = x.len() / rows.max(1);
        for stage in &self.stages {
            match stage {
                Stage::Linear(layer) => {
                    debug_assert_eq!(layer.inputs(), width);
                    layer.forward(current, rows, next);
                    std::mem::swap(current, next);
                    width = layer.outputs();
                }
                Stage::Tanh => tanh_in_place(current),
                Stage::UnitLength => {
                    for row in current.chunks_exact_mut(width) {
                        unit_row(row);
                    }
                }
            }
        }
        current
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
            let fast = PolicyMean::from_vars(&vs, algo).unwrap();
            let mut buffers = Activations::default();
            for rows in [1, 4, 64] {
                let x = Tensor::randn([rows as i64, 11], (tch::Kind::Float, Device::Cpu)) * 3.0;
                let want: Vec<f32> =
                    Vec::try_from(tch::no_grad(|| model.policy_mean(&x)).view([-1])).unwrap();
                let got = fast
                    .forward(
                        &Vec::<f32>::try_from(x.view([-1])).unwrap(),
                        rows,
                        &mut buffers,
                    )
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
