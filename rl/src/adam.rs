//! Adam (PyTorch's update rule) over a `VarStore`'s variables, with its moments kept as named
//! tensors so that a checkpoint can hold them and a resumed run continues the same optimiser.

use tch::{Kind, Tensor, nn};

pub struct Adam {
    /// (name, variable, first moment, second moment), sorted by name.
    slots: Vec<(String, Tensor, Tensor, Tensor)>,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    /// Updates taken so far (for the bias corrections).
    pub steps: u64,
}

impl Adam {
    pub fn new(vs: &nn::VarStore, epsilon: f64) -> Adam {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = variables
            .into_iter()
            .map(|(name, var)| {
                let m = var.zeros_like();
                let v = var.zeros_like();
                (name, var, m, v)
            })
            .collect();
        Adam { slots, beta1: 0.9, beta2: 0.999, epsilon, steps: 0 }
    }

    pub fn zero_grad(&mut self) {
        for (_, var, _, _) in &mut self.slots {
            let mut grad = var.grad();
            if grad.defined() {
                let _ = grad.zero_();
            }
        }
    }

    /// Scales gradients so their global L2 norm is at most `max_norm`; returns the norm before.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.slots.iter().map(|(_, v, _, _)| v.grad()).filter(|g| g.defined()).collect();
            if grads.is_empty() {
                return 0.0;
            }
            let squares: Vec<Tensor> = grads.iter().map(|g| g.square().sum(Kind::Float)).collect();
            let norm = f64::try_from(Tensor::stack(&squares, 0).sum(Kind::Float).sqrt()).unwrap_or(f64::NAN);
            if norm > max_norm {
                let scale = max_norm / (norm + 1e-6);
                for mut g in grads {
                    let _ = g.g_mul_scalar_(scale);
                }
            }
            norm
        })
    }

    /// One Adam step at learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.steps += 1;
        let bias1 = 1.0 - self.beta1.powi(self.steps as i32);
        let bias2 = 1.0 - self.beta2.powi(self.steps as i32);
        tch::no_grad(|| {
            for (_, var, m, v) in &mut self.slots {
                let grad = var.grad();
                if !grad.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(self.beta1).g_add_(&(&grad * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2).g_add_(&(grad.square() * (1.0 - self.beta2)));
                let denom = v.sqrt() / bias2.sqrt() + self.epsilon;
                let _ = var.g_sub_(&(&*m / denom * (lr / bias1)));
            }
        });
    }

    /// Moments as named tensors (`m.<var>`, `v.<var>`), for checkpoints.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.slots
            .iter()
            .flat_map(|(name, _, m, v)| [(format!("m.{name}"), m.shallow_clone()), (format!("v.{name}"), v.shallow_clone())])
            .collect()
    }

    /// Restores moments saved by [`Adam::state`]; every variable must be present with its shape.
    pub fn load_state(&mut self, named: &[(String, Tensor)], steps: u64) -> anyhow::Result<()> {
        let find = |key: &str| named.iter().find(|(n, _)| n == key).map(|(_, t)| t);
        tch::no_grad(|| {
            for (name, _, m, v) in &mut self.slots {
                for (prefix, slot) in [("m", &mut *m), ("v", &mut *v)] {
                    let key = format!("{prefix}.{name}");
                    let saved = find(&key).ok_or_else(|| anyhow::anyhow!("optimiser state lacks {key}"))?;
                    anyhow::ensure!(
                        saved.size() == slot.size(),
                        "optimiser state {key} has shape {:?}, expected {:?}",
                        saved.size(),
                        slot.size()
                    );
                    slot.copy_(saved);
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
            (&x - 3.0).square().sum(Kind::Float).backward();
            adam.step(0.1);
        }
        let got = f64::try_from(x.squeeze()).unwrap();
        assert!((got - 0.1998972).abs() < 1e-6, "{got}");
    }

    #[test]
    fn gradient_norm_is_clipped() {
        let vs = nn::VarStore::new(Device::Cpu);
        let x = vs.root().ones("x", &[4]);
        let mut adam = Adam::new(&vs, 1e-8);
        (&x * 10.0).sum(Kind::Float).backward(); // gradient 10 in each of 4 entries: norm 20
        let norm = adam.clip_grad_norm(0.5);
        assert!((norm - 20.0).abs() < 1e-4);
        let after = f64::try_from(x.grad().norm()).unwrap();
        assert!((after - 0.5).abs() < 1e-4, "{after}");
    }
}
