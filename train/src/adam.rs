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
    // SAFETY: the optimiser's buffers and their slices are contiguous float tensors of numel()
    // f32s; the exclusive borrow stands for exclusive access to the data, since the slices
    // of one buffer are disjoint and a step hands each to one thread at a time.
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

    /// The buffers cut into `threads` runs of whole norm blocks, about equal (some empty when
    /// there are fewer blocks than threads), for the threads of a step to take one each; each
    /// run also holds its part of every buffer in `spares` (of [`Adam::spare_gradients`]'
    /// layout), whose gradients it adds in.
    pub fn slices(&self, threads: usize, spares: &[Tensor]) -> Vec<Slice> {
        let len = self.params.numel();
        let blocks = len.div_ceil(NORM_BLOCK);
        let bound = |i: usize| (blocks * i / threads * NORM_BLOCK).min(len) as i64;
        (0..threads)
            .map(|i| {
                let (start, end) = (bound(i), bound(i + 1));
                let part = |t: &Tensor| t.narrow(0, start, end - start);
                Slice {
                    params: part(&self.params),
                    m: part(&self.m),
                    v: part(&self.v),
                    grads: part(&self.grads),
                    spares: spares.iter().map(part).collect(),
                }
            })
            .collect()
    }

    /// The next step's constants at learning rate `lr`, from the squared norm of every block of
    /// the gradient in order (the slices' [`Slice::sum`], slice after slice): the gradient is
    /// scaled to a global L2 norm of at most `max_grad_norm`. Returns the norm before scaling.
    ///
    /// A non-finite gradient (a diverged loss, or samples that overflow the loss's f32
    /// arithmetic) would turn every weight and moment into NaN for good, and actors refuse
    /// such weights: then there is no rule, the step is skipped (its gradient dropped by
    /// [`Slice::apply`]), and the non-finite norm is returned for the caller to count.
    pub fn rule(
        &mut self,
        block_norms: &[f64],
        lr: f64,
        max_grad_norm: f64,
    ) -> (f64, Option<Rule>) {
        let norm = block_norms.iter().sum::<f64>().sqrt();
        if !norm.is_finite() {
            return (norm, None);
        }
        self.steps += 1;
        let bias1 = 1.0 - self.beta1.powi(self.steps as i32);
        let bias2 = 1.0 - self.beta2.powi(self.steps as i32);
        let scale = if norm > max_grad_norm {
            (max_grad_norm / (norm + 1e-6)) as f32
        } else {
            1.0
        };
        let rule = Rule {
            scale,
            b1: (1.0 - self.beta1) as f32,
            b2: (1.0 - self.beta2) as f32,
            step_size: (lr / bias1) as f32,
            root_bias2: bias2.sqrt() as f32,
            epsilon: self.epsilon as f32,
        };
        (norm, Some(rule))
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

    /// Restores moments saved by [`Adam::state`]; every variable must be present with its
    /// shape, its moments finite and its second moments non-negative (others would turn the
    /// first step's weights into NaN, blamed on the network). Changes nothing on a refusal.
    pub fn load_state(&mut self, named: &[(String, Tensor)], steps: u64) -> anyhow::Result<()> {
        let find = |key: &str| named.iter().find(|(n, _)| n == key).map(|(_, t)| t);
        let mut checked = Vec::with_capacity(2 * self.vars.len());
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
                let values = Vec::<f32>::try_from(saved.to_kind(tch::Kind::Float).view([-1]))?;
                let least = if prefix == "v" {
                    0.0
                } else {
                    f32::NEG_INFINITY
                };
                if let Some(i) = values.iter().position(|x| !x.is_finite() || *x < least) {
                    anyhow::bail!(
                        "optimiser state {key} holds {} at index {i}; moments are finite{}",
                        values[i],
                        if prefix == "v" {
                            " and not negative"
                        } else {
                            ""
                        }
                    );
                }
                checked.push((moments.narrow(0, *offset, *len), saved));
            }
        }
        tch::no_grad(|| {
            for (mut slot, saved) in checked {
                slot.copy_(&saved.view([-1]));
            }
        });
        self.steps = steps;
        Ok(())
    }
}

/// Floats of the gradient per partial sum of its squared norm. The blocks are the buffer's,
/// whatever the slices: the norm adds their sums in order, so it is the same however many
/// threads take a step.
const NORM_BLOCK: usize = 2048;

/// One thread's run of an optimiser step: views of the parameters, the moments, the gradient
/// and the spare gradients over whole norm blocks. A step is [`Slice::sum`] on every slice,
/// [`Adam::rule`] from all their block norms, then [`Slice::apply`] on every slice: the slices
/// are disjoint and both passes elementwise, so the step is the same float for float whichever
/// threads take which slices.
pub struct Slice {
    params: Tensor,
    m: Tensor,
    v: Tensor,
    grads: Tensor,
    spares: Vec<Tensor>,
}

impl Slice {
    /// The same run, for another thread to take in its turn.
    pub fn share(&self) -> Slice {
        Slice {
            params: self.params.shallow_clone(),
            m: self.m.shallow_clone(),
            v: self.v.shallow_clone(),
            grads: self.grads.shallow_clone(),
            spares: self.spares.iter().map(Tensor::shallow_clone).collect(),
        }
    }

    /// Adds the spare gradients into the gradient in order, clearing them; returns the
    /// squared norm of each of the run's blocks.
    pub fn sum(&mut self) -> Vec<f64> {
        let width = Width::widest();
        let mut spares: Vec<&mut [f32]> = self.spares.iter_mut().map(flat).collect();
        let grads = flat(&mut self.grads);
        let mut norms = Vec::with_capacity(grads.len().div_ceil(NORM_BLOCK));
        for (b, block) in grads.chunks_mut(NORM_BLOCK).enumerate() {
            for spare in &mut spares {
                let spare = &mut spare[b * NORM_BLOCK..][..block.len()];
                for (g, s) in block.iter_mut().zip(spare) {
                    *g += *s;
                    *s = 0.0;
                }
            }
            norms.push(width.squared_norm(block));
        }
        norms
    }

    /// Takes the step `rule` gives over the run (no rule: the step is skipped) and clears
    /// its gradient for the next minibatch: the update pass clears each gradient as it reads
    /// it, which saves a pass over the buffer.
    pub fn apply(&mut self, rule: Option<&Rule>) {
        let Some(rule) = rule else {
            flat(&mut self.grads).fill(0.0);
            return;
        };
        let buffers = Buffers {
            params: flat(&mut self.params),
            m: flat(&mut self.m),
            v: flat(&mut self.v),
            grads: flat(&mut self.grads),
        };
        Width::widest().update(rule, buffers);
    }
}

/// The constants of one Adam step: `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
/// `θ ← θ − (lr/b₁)·m / (√v/√b₂ + ε)` with `g` the gradient times `scale`.
#[derive(Clone, Copy, Debug)]
pub struct Rule {
    scale: f32,
    b1: f32,
    b2: f32,
    step_size: f32,
    root_bias2: f32,
    epsilon: f32,
}

struct Buffers<'a> {
    params: &'a mut [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
    grads: &'a mut [f32],
}

// Both passes are elementwise (the norm's sixteen partial sums are fixed by the code), so their
// AVX2 and AVX-512 builds compute the same floats as the baseline's four lanes, two and four
// times as wide: that matters most for the update's square roots and divisions.

#[inline(always)]
fn squared_norm_each(grads: &[f32]) -> f64 {
    // Sixteen partial sums: lanes the compiler vectorises, and less rounding than one.
    let mut partial = [0f32; 16];
    let mut chunks = grads.chunks_exact(16);
    for chunk in &mut chunks {
        for (p, g) in partial.iter_mut().zip(chunk) {
            *p += g * g;
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|&g| (g * g) as f64).sum();
    partial.iter().map(|&p| p as f64).sum::<f64>() + tail
}

#[inline(always)]
fn update_each(rule: &Rule, b: Buffers) {
    for (((p, m), v), g) in b
        .params
        .iter_mut()
        .zip(b.m.iter_mut())
        .zip(b.v.iter_mut())
        .zip(b.grads.iter_mut())
    {
        let grad = *g * rule.scale;
        *g = 0.0;
        *m += rule.b1 * (grad - *m);
        *v += rule.b2 * (grad * grad - *v);
        *p -= rule.step_size * *m / (v.sqrt() / rule.root_bias2 + rule.epsilon);
    }
}

/// The vector widths the two passes are built for.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Width {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Width {
    /// Every width this CPU runs, the widest last.
    fn available() -> Vec<Width> {
        #[allow(unused_mut)]
        let mut widths = vec![Width::Baseline];
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                widths.push(Width::Avx2);
            }
            if std::is_x86_feature_detected!("avx512f") {
                widths.push(Width::Avx512);
            }
        }
        widths
    }

    /// The widest this CPU runs, found once.
    fn widest() -> Width {
        static WIDEST: std::sync::OnceLock<Width> = std::sync::OnceLock::new();
        *WIDEST.get_or_init(|| *Width::available().last().expect("the baseline"))
    }

    /// The gradient's squared L2 norm.
    fn squared_norm(self, grads: &[f32]) -> f64 {
        match self {
            Width::Baseline => squared_norm_each(grads),
            // SAFETY: `available` offers a width only where the CPU has its instructions.
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => unsafe { squared_norm_avx2(grads) },
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => unsafe { squared_norm_avx512(grads) },
        }
    }

    /// The update of every variable, each gradient cleared once read.
    fn update(self, rule: &Rule, b: Buffers) {
        match self {
            Width::Baseline => update_each(rule, b),
            // SAFETY: as in `squared_norm`.
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => unsafe { update_avx2(rule, b) },
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => unsafe { update_avx512(rule, b) },
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn squared_norm_avx2(grads: &[f32]) -> f64 {
    squared_norm_each(grads)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn update_avx2(rule: &Rule, b: Buffers) {
    update_each(rule, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn squared_norm_avx512(grads: &[f32]) -> f64 {
    squared_norm_each(grads)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn update_avx512(rule: &Rule, b: Buffers) {
    update_each(rule, b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tch::Device;

    /// `n` floats uniform within ±2, from `seed`. Not libtorch's generator: it is global, so
    /// tests that seed it beside these would change the draws between two runs of one test
    /// (and these would change theirs).
    fn draw(seed: u64, n: usize) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-2.0..2.0)).collect()
    }

    impl Adam {
        /// A step on one thread, with no spare gradients.
        fn step(&mut self, lr: f64, max_grad_norm: f64) -> f64 {
            let mut whole = self.slices(1, &[]).remove(0);
            let norms = whole.sum();
            let (norm, rule) = self.rule(&norms, lr, max_grad_norm);
            whole.apply(rule.as_ref());
            norm
        }
    }

    #[test]
    fn a_step_is_the_same_on_any_number_of_threads() {
        // Variables of odd lengths over several norm blocks, a gradient and a spare.
        let run = |threads: usize| {
            let vs = nn::VarStore::new(Device::Cpu);
            let vars = [("a", 3 * NORM_BLOCK + 5), ("b", 3), ("c", NORM_BLOCK / 2)];
            for (seed, (name, len)) in (1..).zip(vars) {
                let _ = vs
                    .root()
                    .var_copy(name, &Tensor::from_slice(&draw(seed, len)));
            }
            let mut adam = Adam::new(&vs, 1e-8);
            let len = adam.params.numel();
            let spare = Tensor::from_slice(&draw(10, len));
            adam.gradients().copy_(&Tensor::from_slice(&draw(11, len)));
            let sum = Vec::<f32>::try_from(&adam.gradients() + &spare).unwrap();
            let mut slices = adam.slices(threads, std::slice::from_ref(&spare));
            assert_eq!(slices.len(), threads);
            let norms: Vec<f64> = std::thread::scope(|scope| {
                let sums: Vec<_> = slices.iter_mut().map(|s| scope.spawn(|| s.sum())).collect();
                sums.into_iter().flat_map(|h| h.join().unwrap()).collect()
            });
            let (norm, rule) = adam.rule(&norms, 1e-3, 0.5);
            std::thread::scope(|scope| {
                for slice in &mut slices {
                    scope.spawn(|| slice.apply(rule.as_ref()));
                }
            });
            let exact = sum.iter().map(|g| (*g as f64).powi(2)).sum::<f64>().sqrt();
            assert!(
                (norm - exact).abs() < 1e-6 * exact,
                "{norm} against {exact}"
            );
            for (what, buffer) in [("gradient", adam.gradients()), ("spare", spare)] {
                let cleared = Vec::<f32>::try_from(buffer).unwrap();
                assert!(
                    cleared.iter().all(|g| *g == 0.0),
                    "{threads} threads: {what} cleared"
                );
            }
            let floats = |t: &Tensor| Vec::<f32>::try_from(t).unwrap();
            (norm, floats(&adam.params), floats(&adam.m), floats(&adam.v))
        };
        let one = run(1);
        // Five threads: more than the buffer's four blocks, so one slice is empty.
        for threads in [2, 3, 5] {
            assert!(
                run(threads) == one,
                "{threads} threads and one agree to the bit"
            );
        }
    }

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
    fn every_width_computes_the_same_step_and_clears_the_gradient() {
        let n = 1000 + 7; // whole vectors and a tail
        let (params, m, v, grads) = (draw(1, n), draw(2, n), draw(3, n), draw(4, n));
        let v: Vec<f32> = v.iter().map(|x| x * x).collect();
        let rule = Rule {
            scale: 0.7,
            b1: 0.1,
            b2: 0.001,
            step_size: 3e-4,
            root_bias2: 0.05,
            epsilon: 1e-5,
        };
        let mut runs = Vec::new();
        for width in Width::available() {
            let (mut p, mut m, mut v, mut g): (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) =
                (params.clone(), m.clone(), v.clone(), grads.clone());
            let norm = width.squared_norm(&g);
            let buffers = Buffers {
                params: &mut p,
                m: &mut m,
                v: &mut v,
                grads: &mut g,
            };
            width.update(&rule, buffers);
            assert!(
                g.iter().all(|x| *x == 0.0),
                "{width:?}: the gradient is cleared"
            );
            runs.push((width, (norm, p, m, v)));
        }
        for (width, run) in &runs[1..] {
            assert!(
                *run == runs[0].1,
                "{width:?} and the baseline agree to the bit"
            );
        }
        let (norm, stepped, ..) = &runs[0].1;
        let exact: f64 = grads.iter().map(|g| (*g as f64).powi(2)).sum();
        assert!(
            (norm - exact).abs() < 1e-4 * exact,
            "{norm} against {exact}"
        );
        assert_ne!(stepped, &params, "the step moved the variables");
    }

    #[test]
    fn a_non_finite_gradient_is_skipped_and_the_next_step_is_the_first() {
        // After a NaN step the variable, the moments and the step count are untouched, so
        // the following finite step is exactly the first step of a fresh optimiser.
        let vs = nn::VarStore::new(Device::Cpu);
        let x = vs.root().zeros("x", &[2]);
        let mut adam = Adam::new(&vs, 1e-8);
        adam.gradient("x")
            .unwrap()
            .copy_(&Tensor::from_slice(&[1.0f32, f32::NAN]));
        assert!(adam.step(0.1, 0.5).is_nan());
        assert_eq!(Vec::<f32>::try_from(&x).unwrap(), [0.0, 0.0]);
        assert_eq!(
            Vec::<f32>::try_from(adam.gradients()).unwrap(),
            [0.0, 0.0],
            "the bad gradient is dropped"
        );
        let _ = adam.gradient("x").unwrap().fill_(-6.0);
        adam.step(0.1, f64::INFINITY);
        // A first Adam step moves each variable by lr against its gradient's sign.
        let got = Vec::<f32>::try_from(&x).unwrap();
        assert!(got.iter().all(|v| (v - 0.1).abs() < 1e-6), "{got:?}");
    }

    #[test]
    fn saved_moments_that_are_not_finite_or_negative_are_refused_and_change_nothing() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _a = vs.root().ones("a", &[3]);
        let _b = vs.root().ones("b", &[2]);
        let mut adam = Adam::new(&vs, 1e-8);
        for name in ["a", "b"] {
            let _ = adam.gradient(name).unwrap().fill_(1.0);
        }
        adam.step(0.1, 0.5);
        let moments = |adam: &Adam| -> Vec<Vec<f32>> {
            adam.state()
                .iter()
                .map(|(_, t)| Vec::try_from(t.view([-1])).unwrap())
                .collect()
        };
        let before = moments(&adam);
        for (key, bad, expected) in [
            (
                "m.b",
                f32::NAN,
                "optimiser state m.b holds NaN at index 1; moments are finite",
            ),
            (
                "v.a",
                -5.0,
                "optimiser state v.a holds -5 at index 1; moments are finite and not negative",
            ),
            (
                "v.b",
                f32::INFINITY,
                "optimiser state v.b holds inf at index 1",
            ),
        ] {
            let mut saved: Vec<(String, Tensor)> = adam
                .state()
                .into_iter()
                .map(|(n, t)| (n, t.copy()))
                .collect();
            let slot = saved.iter_mut().find(|(n, _)| n == key).unwrap();
            let _ = slot.1.view([-1]).get(1).fill_(bad as f64);
            let err = adam.load_state(&saved, 9).unwrap_err().to_string();
            assert!(err.contains(expected), "{key}: {err}");
            assert_eq!(moments(&adam), before, "{key}: nothing is loaded");
            assert_eq!(adam.steps, 1);
        }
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
