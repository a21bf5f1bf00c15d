//! Adam (PyTorch's update rule) over a `VarStore`'s variables, with its moments kept as named
//! tensors so that a checkpoint can hold them and a resumed run continues the same optimiser.

use tch::{Kind, Tensor, nn};

/// Adam over all variables of a `VarStore`, which it moves into one flat buffer (each variable
/// becomes a view of it), with the gradients in a second flat buffer of the same layout: an
/// update is then one pass over whole buffers, which matters for networks this small.
pub struct Adam {
    /// (name, variable, offset, length), sorted by name.
    vars: Vec<(String, Tensor, i64, i64)>,
    params: Tensor,
    grads: Tensor,
    m: Tensor,
    v: Tensor,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    /// Updates taken so far (for the bias corrections).
    pub steps: u64,
}

/// The data of a flat float buffer.
fn flat(t: &mut Tensor) -> &mut [f32] {
    debug_assert!(t.is_contiguous() && t.kind() == Kind::Float && t.dim() == 1);
    // SAFETY: the optimiser's buffers are contiguous float tensors of numel() f32s; the
    // exclusive borrow stands for exclusive access to the data.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel()) }
}

impl Adam {
    pub fn new(vs: &nn::VarStore, epsilon: f64) -> Adam {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        let total: i64 = variables.iter().map(|(_, v)| v.numel() as i64).sum();
        let params = Tensor::zeros([total], (Kind::Float, tch::Device::Cpu));
        let mut offset = 0;
        let vars = tch::no_grad(|| {
            variables
                .into_iter()
                .map(|(name, mut var)| {
                    let len = var.numel() as i64;
                    let mut view = params.narrow(0, offset, len).view(var.size().as_slice());
                    view.copy_(&var);
                    var.set_data(&view);
                    offset += len;
                    (name, var, offset - len, len)
                })
                .collect()
        });
        Adam {
            vars,
            grads: params.zeros_like(),
            m: params.zeros_like(),
            v: params.zeros_like(),
            params,
            beta1: 0.9,
            beta2: 0.999,
            epsilon,
            steps: 0,
        }
    }

    /// The slot of variable `name` in the gradient buffer (a view with its shape): what is
    /// added there is what the next [`Adam::step`] follows.
    pub fn gradient(&self, name: &str) -> anyhow::Result<Tensor> {
        self.gradient_in(&self.grads, name)
    }

    /// The slot of variable `name` in `buffer`, a buffer of this optimiser's layout.
    pub fn gradient_in(&self, buffer: &Tensor, name: &str) -> anyhow::Result<Tensor> {
        let (_, var, offset, len) = self
            .vars
            .iter()
            .find(|(n, ..)| n == name)
            .ok_or_else(|| anyhow::anyhow!("the optimiser has no variable {name}"))?;
        Ok(buffer.narrow(0, *offset, *len).view(var.size().as_slice()))
    }

    /// The whole gradient buffer the next [`Adam::step`] follows, flat.
    pub fn gradients(&self) -> Tensor {
        self.grads.shallow_clone()
    }

    /// A zeroed buffer of the gradient buffer's layout, for a thread that computes its share
    /// of a gradient apart and adds it in afterwards.
    pub fn spare_gradients(&self) -> Tensor {
        self.grads.zeros_like()
    }

    pub fn zero_grad(&mut self) {
        flat(&mut self.grads).fill(0.0);
    }

    /// One Adam step at learning rate `lr` after scaling the gradients to a global L2 norm of
    /// at most `max_grad_norm`; returns the norm before scaling.
    pub fn step(&mut self, lr: f64, max_grad_norm: f64) -> f64 {
        self.steps += 1;
        let bias1 = 1.0 - self.beta1.powi(self.steps as i32);
        let bias2 = 1.0 - self.beta2.powi(self.steps as i32);
        let grads = flat(&mut self.grads);
        // Sixteen partial sums: lanes the compiler vectorises, and less rounding than one.
        let mut partial = [0f32; 16];
        let mut chunks = grads.chunks_exact(16);
        for chunk in &mut chunks {
            for (p, g) in partial.iter_mut().zip(chunk) {
                *p += g * g;
            }
        }
        let tail: f64 = chunks.remainder().iter().map(|&g| (g * g) as f64).sum();
        let norm = (partial.iter().map(|&p| p as f64).sum::<f64>() + tail).sqrt();
        let scale = if norm > max_grad_norm {
            (max_grad_norm / (norm + 1e-6)) as f32
        } else {
            1.0
        };
        // m ← β₁m + (1−β₁)g;  v ← β₂v + (1−β₂)g²;  θ ← θ − (lr/b₁)·m / (√v/√b₂ + ε).
        let (b1, b2) = ((1.0 - self.beta1) as f32, (1.0 - self.beta2) as f32);
        let step_size = (lr / bias1) as f32;
        let root_bias2 = bias2.sqrt() as f32;
        let epsilon = self.epsilon as f32;
        for (((p, m), v), g) in flat(&mut self.params)
            .iter_mut()
            .zip(flat(&mut self.m).iter_mut())
            .zip(flat(&mut self.v).iter_mut())
            .zip(grads.iter())
        {
            let g = g * scale;
            *m += b1 * (g - *m);
            *v += b2 * (g * g - *v);
            *p -= step_size * *m / (v.sqrt() / root_bias2 + epsilon);
        }
        norm
    }

    /// Moments as named tensors (`m.<var>`, `v.<var>`), for checkpoints.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .flat_map(|(name, var, offset, len)| {
                let shape = var.size();
                [
                    (
                        format!("m.{name}"),
                        self.m.narrow(0, *offset, *len).view(shape.as_slice()),
                    ),
                    (
                        format!("v.{name}"),
                        self.v.narrow(0, *offset, *len).view(shape.as_slice()),
                    ),
                ]
            })
            .collect()
    }

    /// Restores moments saved by [`Adam::state`]; every variable must be present with its shape.
    pub fn load_state(&mut self, named: &[(String, Tensor)], steps: u64) -> anyhow::Result<()> {
        let find = |key: &str| named.iter().find(|(n, _)| n == key).map(|(_, t)| t);
        tch::no_grad(|| {
            for (name, var, offset, len) in &self.vars {
                for (prefix, moments) in [("m", &self.m), ("v", &self.v)] {
                    let key = format!("{prefix}.{name}");
                    let saved =
                        find(&key).ok_or_else(|| anyhow::anyhow!("optimiser state lacks {key}"))?;
                    anyhow::ensure!(
                        saved.size() == var.size(),
                        "optimiser state {key} has shape {:?}, expected {:?}",
                        saved.size(),
                        var.size()
                    );
                    moments.narrow(0, *offset, *len).copy_(&saved.view([-1]));
                }
            }
            Ok::<_, anyhow::Error>(())
        })?;
        self.steps = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn matches_pytorch_adam_on_a_quadratic() {
        // Minimise (x − 3)² from x = 0 with lr 0.1, by hand with PyTorch's rule:
        // step 1: g = −6, m̂/√v̂ = −1 → x = 0.1.
        // step 2: g = −5.8, m = −1.12, m̂ = 5.894737 (sign aside), v = 0.069604, v̂ = 34.81941,
        //         √v̂ = 5.900797 → x = 0.1 + 0.1·0.998972 = 0.1998972.
        let vs = nn::VarStore::new(Device::Cpu);
        let x = vs.root().zeros("x", &[1]);
        let mut adam = Adam::new(&vs, 1e-8);
        for _ in 0..2 {
            adam.zero_grad();
            let g = 2.0 * (f64::try_from(&x).unwrap() - 3.0);
            let _ = adam.gradient("x").unwrap().fill_(g);
            adam.step(0.1, f64::INFINITY);
        }
        let got = f64::try_from(x.squeeze()).unwrap();
        assert!((got - 0.1998972).abs() < 1e-6, "{got}");
    }

    #[test]
    fn gradient_norm_is_clipped_before_the_update() {
        // Two variables; gradients (10, 10, 10) and (10): global norm 20, clipped to 0.5.
        // With Adam the first step moves each entry by lr whatever the scale, so clipping shows
        // in the second moment: v = 0.001·g² with g = 10·0.5/20 = 0.25.
        let vs = nn::VarStore::new(Device::Cpu);
        let a = vs.root().ones("a", &[3]);
        let _b = vs.root().ones("b", &[1]);
        let mut adam = Adam::new(&vs, 1e-8);
        for name in ["a", "b"] {
            let _ = adam.gradient(name).unwrap().fill_(10.0);
        }
        let norm = adam.step(0.1, 0.5);
        assert!((norm - 20.0).abs() < 1e-4, "{norm}");
        for (name, v) in adam.state().iter().filter(|(n, _)| n.starts_with("v.")) {
            let got = Vec::<f32>::try_from(v.view([-1])).unwrap();
            assert!(
                got.iter().all(|x| (x - 0.001 * 0.0625).abs() < 1e-7),
                "{name}: {got:?}"
            );
        }
        // The variables are views of the optimiser's buffer: the update reached them.
        let after = Vec::<f32>::try_from(&a).unwrap();
        assert!(after.iter().all(|x| (x - 0.9).abs() < 1e-5), "{after:?}");
        assert!(
            adam.gradient("c")
                .unwrap_err()
                .to_string()
                .contains("no variable c")
        );
    }
}
