//! The learner's minibatch step with the backward pass written out: the same objectives as
//! [`crate::loss`] (which states them with libtorch's autograd and stays the reference the
//! tests hold this module to), their gradients accumulated straight into the optimiser's flat
//! gradient buffer. At these sizes (M = 64 rows, 128 units) autograd spends most of a step on
//! bookkeeping, and libtorch's GEMM its own set-up per call: here the matrix products go
//! through the register-tiled kernel the planner uses ([`ptn_model::kernels`]), each layer's
//! weight packed once per optimiser step for its two products (by one thread, for all), and
//! everything elementwise runs in plain Rust over whole activations.

use std::collections::HashMap;
use std::sync::{Arc, RwLock, mpsc};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use tch::{Kind, Tensor, nn};

use ptn_model::handoff::receive;
use ptn_model::kernels::{Panels, gemm_accumulate, tanh_in_place, transpose, unit_row};

use crate::adam::{Adam, Rule, Slice};
use crate::loss::{Batch, LossConfig, columns};
use crate::report::LossStats;
use crate::thread_trial::{ThreadChoice, ThreadTrial};
use ptn_model::config::{Algo, UpdateThreads};

/// The contiguous `f32` data of a tensor.
fn values(t: &Tensor) -> &[f32] {
    debug_assert!(t.is_contiguous() && t.kind() == Kind::Float);
    // SAFETY: a contiguous CPU float tensor holds numel() f32s at data_ptr(), alive as long
    // as the borrowed tensor.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, t.numel()) }
}

fn values_mut(t: &mut Tensor) -> &mut [f32] {
    debug_assert!(t.is_contiguous() && t.kind() == Kind::Float);
    // SAFETY: as in `values`; the exclusive borrow stands for exclusive access to the data.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel()) }
}

/// A row-major matrix of activations or their gradients. The pass keeps its values out of
/// libtorch: a tensor per layer and operation cost a dispatch and an allocation each, a sixth
/// of a step at these sizes.
#[derive(Clone, Debug)]
struct Mat {
    data: Vec<f32>,
    cols: usize,
}

impl Mat {
    fn new(data: Vec<f32>, cols: usize) -> Mat {
        debug_assert!(cols > 0 && data.len().is_multiple_of(cols), "not a matrix");
        Mat { data, cols }
    }

    fn zeros(rows: usize, cols: usize) -> Mat {
        Mat::new(vec![0.0; rows * cols], cols)
    }

    fn rows(&self) -> usize {
        self.data.len() / self.cols
    }

    /// The values of rows `first..first + count`.
    fn row_block(&self, first: usize, count: usize) -> &[f32] {
        &self.data[first * self.cols..(first + count) * self.cols]
    }

    /// Adds `other`'s values (a matrix of the same size) to this one's.
    fn add(&mut self, other: &[f32]) {
        assert_eq!(
            self.data.len(),
            other.len(),
            "adding matrices of other sizes"
        );
        self.add_from_row(0, other);
    }

    /// Adds `other`'s values (whole rows, as wide as this one's) onto the rows from `first` on.
    fn add_from_row(&mut self, first: usize, other: &[f32]) {
        let block = &mut self.data[first * self.cols..];
        assert!(
            other.len() <= block.len() && other.len().is_multiple_of(self.cols),
            "adding rows that do not fit"
        );
        for (x, y) in block.iter_mut().zip(other) {
            *x += y;
        }
    }

    /// Adds the first columns of `wider`'s rows (as many rows, at least as many columns).
    fn add_left_columns(&mut self, wider: &Mat) {
        assert!(
            self.rows() == wider.rows() && self.cols <= wider.cols,
            "adding the left columns of a matrix of other rows or fewer columns"
        );
        let rows = self.data.chunks_exact_mut(self.cols);
        for (row, from) in rows.zip(wider.data.chunks_exact(wider.cols)) {
            for (x, y) in row.iter_mut().zip(from) {
                *x += y;
            }
        }
    }
}

/// `dy ⊙ (1 − y²)`, in place in `dy`: the gradient through `y = tanh(x)`.
fn through_tanh(dy: &mut Mat, y: &Mat) {
    for (g, y) in dy.data.iter_mut().zip(&y.data) {
        *g *= 1.0 - y * y;
    }
}

/// [`unit_row`] of every row; returns the norms.
fn unit_rows(x: &mut Mat) -> Vec<f32> {
    x.data.chunks_exact_mut(x.cols).map(unit_row).collect()
}

/// The gradient through `s = u / max(‖u‖, 1e-6)` given `ds` and `s`: `(ds − s·⟨s, ds⟩)/‖u‖`,
/// or `ds / 1e-6` where the norm was clamped.
fn through_unit_rows(ds: &Mat, s: &Mat, norms: &[f32]) -> Mat {
    let mut du = ds.clone();
    for ((g, s), &norm) in du
        .data
        .chunks_exact_mut(s.cols)
        .zip(s.data.chunks_exact(s.cols))
        .zip(norms)
    {
        let along = if norm > 1e-6 {
            g.iter().zip(s).map(|(g, s)| g * s).sum::<f32>()
        } else {
            0.0
        };
        for (g, s) in g.iter_mut().zip(s) {
            *g = (*g - s * along) / norm;
        }
    }
    du
}

/// Sets `t` to the transpose of the row-major `rows × cols` matrix `x`.
fn transpose_into(x: &[f32], rows: usize, cols: usize, t: &mut Vec<f32>) {
    assert_eq!(x.len(), rows * cols, "transpose: not {rows} × {cols}");
    // Every value is written.
    t.resize(x.len(), 0.0);
    transpose(x, (rows, cols, cols), t, rows);
}

/// Rows of `[left | right]`.
fn side_by_side(left: &[f32], left_cols: usize, right: &[f32], right_cols: usize) -> Mat {
    let mut out = Vec::with_capacity(left.len() + right.len());
    for (l, r) in left
        .chunks_exact(left_cols)
        .zip(right.chunks_exact(right_cols))
    {
        out.extend_from_slice(l);
        out.extend_from_slice(r);
    }
    Mat::new(out, left_cols + right_cols)
}

/// A layer's weight packed for the two products it takes part in, one copy that every
/// thread's replica of the layer reads: packed again after each optimiser step that moves
/// the weight, by the thread [`Objective`] gives the layer to.
struct Packed {
    /// `Wᵀ`, `[in][out]`: the forward pass's `x·Wᵀ`.
    input_major: Panels,
    /// `W`, `[out][in]`: the input gradient's `dy·W`.
    output_major: Panels,
}

/// Every layer's [`Packed`], by the layer's name.
type PackedLayers = HashMap<String, Arc<RwLock<Packed>>>;

/// An empty [`Packed`] for every linear layer of `vs`'s network (every 2-D `*.weight`).
fn packed_layers(vs: &nn::VarStore) -> PackedLayers {
    let empty = || Packed {
        input_major: Panels::empty(),
        output_major: Panels::empty(),
    };
    vs.variables()
        .into_iter()
        .filter(|(_, var)| var.dim() == 2)
        .filter_map(|(name, _)| Some(name.strip_suffix(".weight")?.to_owned()))
        .map(|layer| (layer, Arc::new(RwLock::new(empty()))))
        .collect()
}

/// A linear layer's weight `[out, in]` and bias (the network's variables) with their slots
/// in one or more flat gradient buffers of the optimiser's layout, and the weight packed
/// (the copy every replica of the layer reads).
struct Dense {
    weight: Tensor,
    bias: Tensor,
    /// The weight's and the bias's gradient slots, a pair per buffer; gradients land in the
    /// pair `into` names.
    grads: Vec<(Tensor, Tensor)>,
    into: usize,
    packed: Arc<RwLock<Packed>>,
    /// `dyᵀ` and `x` of the weight gradient's product, in buffers kept from step to step.
    dy_transposed: Vec<f32>,
    x_packed: Panels,
    /// The weight's `[out, in]`, kept: asking the tensor costs a call into libtorch and an
    /// allocation, several times a layer and step.
    outputs: usize,
    inputs: usize,
}

/// Where a replica's layers come from: the network's variables, with their gradient slots in
/// `buffers`, buffers of `adam`'s layout, and their packed weights, shared.
struct Slots<'a> {
    vars: HashMap<String, Tensor>,
    adam: &'a Adam,
    buffers: &'a [Tensor],
    packed: &'a PackedLayers,
}

impl Slots<'_> {
    /// Variable `key` and its gradient slot in each buffer.
    fn get(&self, key: &str) -> Result<(Tensor, Vec<Tensor>)> {
        let var = self
            .vars
            .get(key)
            .with_context(|| format!("no {key} in the network"))?;
        let slots = self.buffers.iter().map(|b| self.adam.gradient_in(b, key));
        Ok((var.shallow_clone(), slots.collect::<Result<_>>()?))
    }
}

impl Dense {
    fn new(slots: &Slots, name: &str) -> Result<Dense> {
        let var = |part: &str| slots.get(&format!("{name}.{part}"));
        let (weight, weight_grads) = var("weight")?;
        let (bias, bias_grads) = var("bias")?;
        let (outputs, inputs) = match weight.size()[..] {
            [outputs, inputs] => (outputs as usize, inputs as usize),
            ref shape => anyhow::bail!("{name}.weight is {shape:?}, not a matrix"),
        };
        let packed = slots
            .packed
            .get(name)
            .with_context(|| format!("no layer {name}"))?;
        Ok(Dense {
            outputs,
            inputs,
            weight,
            bias,
            grads: weight_grads.into_iter().zip(bias_grads).collect(),
            into: 0,
            packed: Arc::clone(packed),
            dy_transposed: Vec::new(),
            x_packed: Panels::empty(),
        })
    }

    /// Packs the weight as it is now, for every replica of the layer.
    fn pack(&self) {
        let (outputs, inputs) = (self.outputs, self.inputs);
        let weight = values(&self.weight);
        let mut packed = self.packed.write().expect("a layer packed whole");
        packed
            .input_major
            .repack_transposed(weight, outputs, inputs);
        packed.output_major.repack(weight, outputs, inputs);
    }

    /// The weight as last packed.
    fn packed(&self) -> std::sync::RwLockReadGuard<'_, Packed> {
        self.packed.read().expect("a layer packed whole")
    }

    /// `y = x·Wᵀ + b`.
    fn forward(&self, x: &Mat) -> Mat {
        let bias = values(&self.bias);
        let mut y = Vec::with_capacity(x.rows() * self.outputs);
        for _ in 0..x.rows() {
            y.extend_from_slice(bias);
        }
        gemm_accumulate(&x.data, self.packed().input_major.all(), &mut y);
        Mat::new(y, self.outputs)
    }

    /// Adds this layer's share of the gradient, `dW = dyᵀ·x` and `db = Σ_rows dy`.
    fn accumulate(&mut self, x: &Mat, dy: &Mat) {
        let (outputs, inputs) = (self.outputs, self.inputs);
        let (x, dy) = (&x.data[..], &dy.data[..]);
        let rows = dy.len() / outputs;
        transpose_into(dy, rows, outputs, &mut self.dy_transposed);
        self.x_packed.repack(x, rows, inputs);
        let (weight_grad, bias_grad) = &mut self.grads[self.into];
        gemm_accumulate(
            &self.dy_transposed,
            self.x_packed.all(),
            values_mut(weight_grad),
        );
        let bias_grad = values_mut(bias_grad);
        for row in dy.chunks_exact(outputs) {
            for (b, g) in bias_grad.iter_mut().zip(row) {
                *b += g;
            }
        }
    }

    /// `dx = dy·W`.
    fn input_grad(&self, dy: &Mat) -> Mat {
        let mut dx = Mat::zeros(dy.rows(), self.inputs);
        gemm_accumulate(&dy.data, self.packed().output_major.all(), &mut dx.data);
        dx
    }
}

/// Tanh layers, the last one linear unless `tanh_out`.
struct Mlp {
    layers: Vec<Dense>,
    tanh_out: bool,
}

/// What an [`Mlp`]'s forward pass keeps for its backward pass.
struct MlpPass {
    /// The input of every layer.
    inputs: Vec<Mat>,
    out: Mat,
}

impl Mlp {
    fn new(slots: &Slots, names: &[String], tanh_out: bool) -> Result<Mlp> {
        Ok(Mlp {
            layers: names
                .iter()
                .map(|n| Dense::new(slots, n))
                .collect::<Result<_>>()?,
            tanh_out,
        })
    }

    fn forward(&self, x: Mat) -> MlpPass {
        let mut inputs = Vec::with_capacity(self.layers.len());
        let mut h = x;
        for (i, layer) in self.layers.iter().enumerate() {
            let mut next = layer.forward(&h);
            if i + 1 < self.layers.len() || self.tanh_out {
                tanh_in_place(&mut next.data);
            }
            inputs.push(h);
            h = next;
        }
        MlpPass { inputs, out: h }
    }

    /// Accumulates the layers' gradients from `d_out`; returns the input's gradient when
    /// asked for.
    fn backward(&mut self, pass: &MlpPass, mut d_out: Mat, input_grad: bool) -> Option<Mat> {
        if self.tanh_out {
            through_tanh(&mut d_out, &pass.out);
        }
        let mut g = d_out;
        for (i, layer) in self.layers.iter_mut().enumerate().rev() {
            layer.accumulate(&pass.inputs[i], &g);
            if i == 0 {
                return input_grad.then(|| layer.input_grad(&g));
            }
            g = layer.input_grad(&g);
            through_tanh(&mut g, &pass.inputs[i]);
        }
        None
    }
}

/// `huber(x)` with δ = 1 and its derivative.
fn huber(x: f32) -> (f32, f32) {
    if x.abs() < 1.0 {
        (0.5 * x * x, x)
    } else {
        (x.abs() - 0.5, x.signum())
    }
}

/// PyTorch's gradient split of `max(a, b)`/`min(a, b)`: the chosen side takes it all, ties
/// share it.
fn chosen(first_wins: bool, tie: bool) -> (f32, f32) {
    if tie {
        (0.5, 0.5)
    } else if first_wins {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    }
}

/// [`crate::loss::clipped_huber`] of one row and its derivative in the prediction.
fn clipped_huber(prediction: f32, old: f32, target: f32, epsilon: f32) -> (f32, f32) {
    let step = prediction - old;
    let inside = (-epsilon..=epsilon).contains(&step) as u8 as f32;
    let clipped = old + step.clamp(-epsilon, epsilon);
    let (a, da) = huber(prediction - target);
    let (b, db) = huber(clipped - target);
    let (wa, wb) = chosen(a > b, a == b);
    (a.max(b), wa * da + wb * db * inside)
}

/// `½·max((v − R)², (v_clip − R)²)` of one row (PPO2's value loss) and its derivative in v.
fn clipped_square(value: f32, old: f32, target: f32, epsilon: f32) -> (f32, f32) {
    let step = value - old;
    let inside = (-epsilon..=epsilon).contains(&step) as u8 as f32;
    let clipped = old + step.clamp(-epsilon, epsilon);
    let (a, b) = ((value - target).powi(2), (clipped - target).powi(2));
    let (wa, wb) = chosen(a > b, a == b);
    (
        0.5 * a.max(b),
        wa * (value - target) + wb * (clipped - target) * inside,
    )
}

/// The clipped surrogate `−min(ρ·A, clip(ρ, 1±ε)·A)` of one row and its derivative in ρ.
fn surrogate(ratio: f32, advantage: f32, epsilon: f32) -> (f32, f32) {
    let inside = (1.0 - epsilon..=1.0 + epsilon).contains(&ratio) as u8 as f32;
    let unclipped = ratio * advantage;
    let clipped = ratio.clamp(1.0 - epsilon, 1.0 + epsilon) * advantage;
    let (wu, wc) = chosen(unclipped < clipped, unclipped == clipped);
    (
        -unclipped.min(clipped),
        -(wu * advantage + wc * advantage * inside),
    )
}

/// The Gaussian policy's log-density terms for one row: `z = (a − μ)·e^{−log σ}`.
struct Gaussian<'a> {
    log_std: &'a [f32],
    inv_std: Vec<f32>,
    /// `Σ log σ + ½·dims·ln 2π`.
    constant: f32,
    /// The entropy `Σ (log σ + ½·ln 2πe)`.
    entropy: f32,
}

impl<'a> Gaussian<'a> {
    fn new(log_std: &'a [f32]) -> Gaussian<'a> {
        let ln_2pi = (2.0 * std::f32::consts::PI).ln();
        let sum: f32 = log_std.iter().sum();
        Gaussian {
            log_std,
            inv_std: log_std.iter().map(|l| (-l).exp()).collect(),
            constant: sum + 0.5 * log_std.len() as f32 * ln_2pi,
            entropy: sum + log_std.len() as f32 * 0.5 * (ln_2pi + 1.0),
        }
    }

    fn log_prob(&self, action: &[f32], mean: &[f32]) -> f32 {
        let squares: f32 = action
            .iter()
            .zip(mean)
            .zip(&self.inv_std)
            .map(|((a, m), s)| ((a - m) * s).powi(2))
            .sum();
        -0.5 * squares - self.constant
    }

    /// Adds `g·∂log π/∂μ` to `d_mean` and `g·∂log π/∂log σ` to `d_log_std`.
    fn backward(
        &self,
        g: f32,
        action: &[f32],
        mean: &[f32],
        d_mean: &mut [f32],
        d_log_std: &mut [f32],
    ) {
        for j in 0..self.log_std.len() {
            let z = (action[j] - mean[j]) * self.inv_std[j];
            d_mean[j] += g * z * self.inv_std[j];
            d_log_std[j] += g * (z * z - 1.0);
        }
    }

    /// One row's clipped surrogate `−min(ρ·A, clip(ρ, 1±ε)·A)`, ρ = π(a)/π_old(a), with
    /// `scale` times its gradient added to `d_mean` and `d_log_std`.
    #[allow(clippy::too_many_arguments)]
    fn surrogate_row(
        &self,
        action: &[f32],
        mean: &[f32],
        old_log_prob: f32,
        advantage: f32,
        epsilon: f32,
        scale: f32,
        d_mean: &mut [f32],
        d_log_std: &mut [f32],
    ) -> PolicyRow {
        let log_ratio = self.log_prob(action, mean) - old_log_prob;
        let ratio = log_ratio.exp();
        let (loss, d_ratio) = surrogate(ratio, advantage, epsilon);
        self.backward(scale * d_ratio * ratio, action, mean, d_mean, d_log_std);
        PolicyRow {
            loss,
            approx_kl: ratio - 1.0 - log_ratio,
            clipped: ((ratio - 1.0).abs() > epsilon) as u8 as f32,
        }
    }
}

/// A row's surrogate loss and its depth-0 diagnostics: `(ρ − 1) − ln ρ` and whether ρ left
/// the clip range.
struct PolicyRow {
    loss: f32,
    approx_kl: f32,
    clipped: f32,
}

/// The rows of a minibatch, gathered from the iteration's batch.
struct Rows {
    /// `[M, obs_dim]` observations.
    obs: Mat,
    /// Per depth 0..=d: `[M, act_dim]` actions and `M` rows of the target columns.
    actions: Vec<Vec<f32>>,
    targets: Vec<Vec<f32>>,
    /// M, kept as a number: the per-row terms read it on every row, where asking the tensor
    /// would cost a call into libtorch and an allocation each time.
    len: usize,
    act_dim: usize,
}

/// Rows of the iteration's batch for a thread to gather itself: the thread that computes a
/// share gathers it, in parallel with the others, into its own core's cache. The batch goes
/// as shallow clones (a reference count each), a libtorch tensor being `Send` but not `Sync`.
struct Pick {
    batch: Batch,
    rows: Vec<i64>,
    depths: usize,
}

impl Pick {
    fn gather(&self) -> Rows {
        Rows::gather(&self.batch, &self.rows, self.depths)
    }
}

/// Sample `r`'s row of one depth's look-ahead table (of [`Batch::lookahead`]): its action's
/// `act_dim` values, then the target columns.
fn lookahead_row(table: &[f32], act_dim: usize, r: i64) -> &[f32] {
    let width = act_dim + columns::COUNT;
    &table[r as usize * width..][..width]
}

impl Rows {
    fn gather(batch: &Batch, rows: &[i64], depths: usize) -> Rows {
        let obs_dim = batch.obs.size()[1] as usize;
        let act_dim = batch.act_dim as usize;
        let obs = values(&batch.obs);
        let mut x = Vec::with_capacity(rows.len() * obs_dim);
        for &r in rows {
            let r = r as usize;
            x.extend_from_slice(&obs[r * obs_dim..(r + 1) * obs_dim]);
        }
        let (mut actions, mut targets) = (Vec::new(), Vec::new());
        for table in &batch.lookahead[..depths] {
            let table = values(table);
            let (mut a, mut t) = (Vec::new(), Vec::new());
            for &r in rows {
                let row = lookahead_row(table, act_dim, r);
                a.extend_from_slice(&row[..act_dim]);
                t.extend_from_slice(&row[act_dim..]);
            }
            actions.push(a);
            targets.push(t);
        }
        Rows {
            obs: Mat::new(x, obs_dim),
            actions,
            targets,
            len: rows.len(),
            act_dim,
        }
    }

    fn target(&self, depth: usize, row: usize, column: usize) -> f32 {
        self.targets[depth][row * columns::COUNT + column]
    }
}

/// PTN's and PPN's network seen as layers, for the hand-written pass.
struct TreeLayers {
    encoder: Mlp,
    transition: [Dense; 2],
    policy: Mlp,
    value: Mlp,
    reward: Mlp,
}

/// PPO's actor and critic.
struct PpoLayers {
    actor: Mlp,
    critic: Mlp,
}

#[allow(clippy::large_enum_variant)] // one per thread, made once
enum Layers {
    Tree(TreeLayers),
    Ppo(PpoLayers),
}

impl Layers {
    /// Every linear layer, in the order the objective's packing plan numbers them.
    fn dense_mut(&mut self) -> Vec<&mut Dense> {
        match self {
            Layers::Tree(TreeLayers {
                encoder,
                transition,
                policy,
                value,
                reward,
            }) => [encoder, policy, value, reward]
                .into_iter()
                .flat_map(|mlp| &mut mlp.layers)
                .chain(transition)
                .collect(),
            Layers::Ppo(PpoLayers { actor, critic }) => {
                actor.layers.iter_mut().chain(&mut critic.layers).collect()
            }
        }
    }
}

/// The network's layers as one thread of a minibatch step sees them: the same weights as
/// every other thread's, their gradients landing in this replica's own slots (in one of its
/// buffers, the one [`Replica::direct`] names).
struct Replica {
    layers: Layers,
    log_std: Tensor,
    log_std_grads: Vec<Tensor>,
    into: usize,
}

/// The objective of a run with its gradient, by hand, over one or more threads. PTN's and
/// PPN's minibatches are cut into a share of rows per thread the objective may use (the last
/// share the smaller): since the loss is a sum over rows (each weighed by what the whole
/// minibatch decides, see [`Whole`]), the shares' gradients add up to the one-thread gradient,
/// up to the order of float additions. The cut and the order of the sums are the objective's,
/// not the step's: a step on fewer threads takes the remaining shares in turn on the calling
/// thread, so the timed choice of `UpdateThreads::FasterOf` changes no float. PPO's two
/// threads take its actor and its critic, which give the one-thread gradient exactly. The
/// optimiser's step that follows is shared out too, by [`Slice`]s of its buffers, which give
/// the one-thread step exactly.
pub struct Objective {
    cfg: LossConfig,
    /// The calling thread's layers, with slots in the optimiser's gradient buffer and in
    /// every spare one.
    main: Replica,
    helpers: Helpers,
    /// A buffer of the optimiser's layout per share after the first, added into the
    /// optimiser's gradient in order and zeroed by every step's [`Slice::sum`].
    spares: Vec<Tensor>,
    /// A slice of the optimiser's buffers per thread the objective may use: helper i takes
    /// slice i + 1 in a step that uses it, the calling thread the others.
    slices: Vec<Slice>,
    /// The squared norm of every block of the gradient the last step summed, for
    /// [`Objective::apply`].
    block_norms: Vec<f64>,
    /// The threads of the last step, which its optimiser step runs on too.
    stepped_on: usize,
    /// The threads a step runs on when it is not timed (the most there are until the first
    /// trial has chosen).
    threads: usize,
    /// `UpdateThreads::FasterOf`'s timing of one thread against the most.
    trial: Option<ThreadTrial>,
    /// When the step under way began, where the trial times it: a step is timed from its
    /// [`Objective::minibatch`] to the end of its [`Objective::apply`], whose share of the
    /// work also depends on the threads.
    timed_since: Option<Instant>,
    /// The trial's latest choice, until [`Objective::take_choice`] takes it.
    choice: Option<ThreadChoice>,
    /// Whether the layers' shared [`Packed`] weights are the network's as they are now.
    packed: bool,
    /// The layers each thread packs, for a step on 1, 2, … threads (shared, so that sending
    /// a helper its layers allocates nothing).
    pack_plans: Vec<Vec<Arc<[usize]>>>,
}

/// Layers (by the floats of their weights) dealt out to `threads` threads to pack, about
/// equal floats each: the largest first, each to the thread with the fewest so far.
fn deal(sizes: &[usize], threads: usize) -> Vec<Arc<[usize]>> {
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&layer| std::cmp::Reverse(sizes[layer]));
    let mut shares = vec![(0, Vec::new()); threads];
    for layer in order {
        let fewest = shares.iter_mut().min_by_key(|(floats, _)| *floats);
        let (floats, layers) = fewest.expect("at least one thread");
        *floats += sizes[layer];
        layers.push(layer);
    }
    shares
        .into_iter()
        .map(|(_, layers)| layers.into())
        .collect()
}

/// One transition's forward pass, kept for its backward pass.
struct Transition {
    /// `[u_j, a]`, the input of layer j.
    inputs: [Mat; 2],
    /// `tanh` outputs of the two layers.
    outputs: [Mat; 2],
    norms: Vec<f32>,
    next: Mat,
}

impl TreeLayers {
    fn transition(&self, state: &Mat, action: &[f32], act_dim: usize) -> Transition {
        let mut u = state.clone();
        let mut inputs = Vec::with_capacity(2);
        let mut outputs = Vec::with_capacity(2);
        for layer in &self.transition {
            let input = side_by_side(&u.data, u.cols, action, act_dim);
            let mut out = layer.forward(&input);
            tanh_in_place(&mut out.data);
            u.add(&out.data);
            inputs.push(input);
            outputs.push(out);
        }
        let norms = unit_rows(&mut u);
        Transition {
            inputs: [inputs.remove(0), inputs.remove(0)],
            outputs: [outputs.remove(0), outputs.remove(0)],
            norms,
            next: u,
        }
    }

    /// The gradient on the transition's input state, accumulating its layers' gradients.
    fn transition_backward(&mut self, pass: &Transition, d_next: &Mat) -> Mat {
        let mut du = through_unit_rows(d_next, &pass.next, &pass.norms);
        for j in (0..2).rev() {
            let mut dq = du.clone();
            through_tanh(&mut dq, &pass.outputs[j]);
            self.transition[j].accumulate(&pass.inputs[j], &dq);
            du.add_left_columns(&self.transition[j].input_grad(&dq));
        }
        du
    }
}

impl Replica {
    /// The layers of `vs`'s network (as [`ptn_model::networks::Model`] names them), with
    /// gradient slots in each of `buffers`, the first in use, and their weights packed in
    /// `packed`.
    fn new(
        vs: &nn::VarStore,
        adam: &Adam,
        buffers: &[Tensor],
        packed: &PackedLayers,
        algo: Algo,
    ) -> Result<Replica> {
        let slots = Slots {
            vars: vs.variables(),
            adam,
            buffers,
            packed,
        };
        let names = |prefix: &str, parts: &[&str]| -> Vec<String> {
            parts.iter().map(|p| format!("{prefix}.{p}")).collect()
        };
        let head = |name: &str| Mlp::new(&slots, &names(name, &["hidden", "out"]), false);
        let layers = match algo {
            Algo::Ppo => {
                let parts = ["0", "1", "2", "out"];
                Layers::Ppo(PpoLayers {
                    actor: Mlp::new(&slots, &names("actor", &parts), false)?,
                    critic: Mlp::new(&slots, &names("critic", &parts), false)?,
                })
            }
            Algo::Ppn | Algo::Ptn => Layers::Tree(TreeLayers {
                encoder: Mlp::new(&slots, &names("encoder", &["0", "1"]), true)?,
                transition: [
                    Dense::new(&slots, "transition.0")?,
                    Dense::new(&slots, "transition.1")?,
                ],
                policy: head("policy")?,
                value: head("value")?,
                reward: head("reward")?,
            }),
        };
        let (log_std, log_std_grads) = slots.get("log_std")?;
        Ok(Replica {
            layers,
            log_std,
            log_std_grads,
            into: 0,
        })
    }

    /// Sends the gradients of the steps to come into buffer `into` (of those it was made with).
    fn direct(&mut self, into: usize) {
        assert!(into < self.log_std_grads.len(), "no gradient buffer {into}");
        if into == self.into {
            return;
        }
        self.into = into;
        for dense in self.layers.dense_mut() {
            dense.into = into;
        }
    }

    /// Packs the weights of `layers` (numbered as [`Layers::dense_mut`] lists them) as they
    /// are now, for every replica.
    fn pack(&mut self, layers: &[usize]) {
        let dense = self.layers.dense_mut();
        for &layer in layers {
            dense[layer].pack();
        }
    }

    /// Adds the gradient of this `share` of the terms of `part` to the buffer in use, from
    /// the weights as last packed (by any replica); returns their part of the loss and its
    /// statistics.
    fn step(&mut self, cfg: &LossConfig, part: &Rows, whole: &Whole, share: Share) -> LossStats {
        let (log_std, log_std_grad) = (&self.log_std, &mut self.log_std_grads[self.into]);
        tch::no_grad(|| match (&mut self.layers, share) {
            (Layers::Tree(net), Share::Rows { first }) => {
                tree_step(net, log_std, log_std_grad, cfg, part, whole, first)
            }
            (Layers::Ppo(net), Share::Rows { first: true }) => {
                let mut stats =
                    ppo_policy_step(&mut net.actor, log_std, log_std_grad, cfg, part, whole);
                stats.add(&ppo_value_step(&mut net.critic, cfg, part, whole));
                stats
            }
            (Layers::Ppo(net), Share::Actor) => {
                ppo_policy_step(&mut net.actor, log_std, log_std_grad, cfg, part, whole)
            }
            (Layers::Ppo(net), Share::Critic) => ppo_value_step(&mut net.critic, cfg, part, whole),
            _ => unreachable!("PTN's and PPN's steps are shared out by rows, PPO's by network"),
        })
    }
}

/// What one thread computes of a minibatch's loss and gradient.
#[derive(Clone, Copy)]
enum Share {
    /// Every term of its rows. The `first` share of a minibatch also carries the terms taken
    /// once per minibatch: the entropy bonus and the logged entropy. (PPO's rows are never
    /// shared out: on one thread it takes them all, as the first share.)
    Rows { first: bool },
    /// PPO's policy terms (the actor and log σ, with the entropy bonus) of every row.
    Actor,
    /// PPO's value terms (the critic) of every row.
    Critic,
}

/// What a helper is asked to do, in a step's order.
enum Job {
    /// Its share of a minibatch's gradient.
    Share(Pick, Whole),
    /// [`Slice::sum`] on its slice of the optimiser's buffers.
    Sum,
    /// [`Slice::apply`] on its slice.
    Apply(Option<Rule>),
    /// [`Replica::pack`] of these layers, once every slice is applied.
    Pack(Arc<[usize]>),
}

/// A helper's answer to each [`Job`].
enum Reply {
    Stats(LossStats),
    Norms(Vec<f64>),
    /// An `Apply` or a `Pack` done.
    Done,
}

/// A thread that keeps its replica and its slice of the optimiser's buffers for the run, and
/// computes its `share` of every minibatch sent to it, then its part of the optimiser's step.
/// It lives as long as the objective: a thread started per step would pay libtorch's and its
/// BLAS's per-thread set-up on every minibatch.
struct Helper {
    jobs: Option<mpsc::Sender<Job>>,
    done: mpsc::Receiver<Reply>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Helper {
    fn start(replica: Replica, mut slice: Slice, cfg: LossConfig, share: Share) -> Result<Helper> {
        let (jobs, inbox) = mpsc::channel::<Job>();
        let (outbox, done) = mpsc::channel();
        let torch_threads = tch::get_num_threads();
        let mut replica = replica;
        let thread = std::thread::Builder::new()
            .name("update-share".into())
            .spawn(move || {
                // A thread's libtorch settings are its own.
                tch::set_num_threads(torch_threads);
                while let Ok(job) = receive(&inbox) {
                    let reply = match job {
                        Job::Share(pick, whole) => {
                            let part = pick.gather();
                            Reply::Stats(replica.step(&cfg, &part, &whole, share))
                        }
                        Job::Sum => Reply::Norms(slice.sum()),
                        Job::Apply(rule) => {
                            slice.apply(rule.as_ref());
                            Reply::Done
                        }
                        Job::Pack(layers) => {
                            replica.pack(&layers);
                            Reply::Done
                        }
                    };
                    if outbox.send(reply).is_err() {
                        break;
                    }
                }
            })
            .context("starting a thread of the minibatch step")?;
        Ok(Helper {
            jobs: Some(jobs),
            done,
            thread: Some(thread),
        })
    }

    fn send(&mut self, job: Job) {
        let sent = self.jobs.as_ref().map(|jobs| jobs.send(job));
        if !matches!(sent, Some(Ok(()))) {
            self.stopped();
        }
    }

    /// Waits for the answer to the job sent last.
    fn finish(&mut self) -> Reply {
        match receive(&self.done) {
            Ok(reply) => reply,
            Err(_) => self.stopped(),
        }
    }

    /// Waits for the statistics of the share sent last.
    fn stats(&mut self) -> LossStats {
        match self.finish() {
            Reply::Stats(stats) => stats,
            _ => unreachable!("a share is answered with its statistics"),
        }
    }

    /// The thread ended, which it does only by panicking: raises its panic here.
    fn stopped(&mut self) -> ! {
        match self.thread.take().map(|thread| thread.join()) {
            Some(Err(panic)) => std::panic::resume_unwind(panic),
            _ => panic!("a thread of the minibatch step stopped"),
        }
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The threads of a minibatch step beside the calling one, and what they take.
enum Helpers {
    /// A share of the rows each (none: the calling thread takes the whole step). Helper i's
    /// gradients land in the objective's spare buffer i.
    Rows(Vec<Helper>),
    /// PPO's critic on every row while the calling thread takes the actor: the two networks
    /// share no weight, so the split costs no extra arithmetic, and the critic's gradients
    /// land straight in the optimiser's buffer, in slots the actor's never touch.
    Critic(Helper),
}

impl Helpers {
    /// The helpers a step on `threads` threads uses.
    fn in_use(&mut self, threads: usize) -> &mut [Helper] {
        match self {
            Helpers::Critic(critic) if threads >= 2 => std::slice::from_mut(critic),
            Helpers::Critic(_) => &mut [],
            Helpers::Rows(helpers) => &mut helpers[..threads - 1],
        }
    }
}

/// What every share of a minibatch is weighed by, decided by the whole minibatch: per depth,
/// the rows with a term there (at least 1; PPO: every row).
#[derive(Clone)]
struct Whole {
    present: Vec<f32>,
}

impl Whole {
    /// The minibatch `rows` of `batch`, read where they lie, before any thread gathers them.
    fn of(cfg: &LossConfig, batch: &Batch, rows: &[i64]) -> Whole {
        let present = if cfg.algo == Algo::Ppo {
            vec![rows.len() as f32]
        } else {
            let act_dim = batch.act_dim as usize;
            batch.lookahead[..unrolled_states(cfg)]
                .iter()
                .map(|table| {
                    let table = values(table);
                    let mask = |r: i64| lookahead_row(table, act_dim, r)[act_dim + columns::MASK];
                    rows.iter().map(|&r| mask(r)).sum::<f32>().max(1.0)
                })
                .collect()
        };
        Whole { present }
    }
}

impl Objective {
    /// The objective over `update_threads` threads (at least 1; PPO uses two at most) of
    /// `vs`'s network, its gradients landing in `adam`'s buffer.
    pub fn new(
        vs: &nn::VarStore,
        adam: &Adam,
        cfg: LossConfig,
        update_threads: UpdateThreads,
    ) -> Result<Objective> {
        let threads = update_threads.most();
        ensure!(threads >= 1, "a minibatch step needs at least one thread");
        let by_network = cfg.algo == Algo::Ppo && threads >= 2;
        let spares: Vec<Tensor> = match by_network {
            true => Vec::new(),
            false => (1..threads).map(|_| adam.spare_gradients()).collect(),
        };
        let buffers: Vec<Tensor> = std::iter::once(&adam.gradients())
            .chain(&spares)
            .map(Tensor::shallow_clone)
            .collect();
        let packed = packed_layers(vs);
        let mut main = Replica::new(vs, adam, &buffers, &packed, cfg.algo)?;
        let dense = main.layers.dense_mut();
        let sizes: Vec<usize> = dense.iter().map(|d| d.outputs * d.inputs).collect();
        let pack_plans = (1..=threads).map(|t| deal(&sizes, t)).collect();
        let slices = adam.slices(threads, &spares);
        let helpers = if by_network {
            let critic = Replica::new(vs, adam, &buffers, &packed, cfg.algo)?;
            Helpers::Critic(Helper::start(
                critic,
                slices[1].share(),
                cfg,
                Share::Critic,
            )?)
        } else {
            let share = spares.iter().zip(&slices[1..]).map(|(buffer, slice)| {
                let buffers = std::slice::from_ref(buffer);
                let replica = Replica::new(vs, adam, buffers, &packed, cfg.algo)?;
                Helper::start(replica, slice.share(), cfg, Share::Rows { first: false })
            });
            Helpers::Rows(share.collect::<Result<_>>()?)
        };
        let trial = match update_threads {
            UpdateThreads::FasterOf(most) if most >= 2 => Some(ThreadTrial::new(most)),
            _ => None,
        };
        Ok(Objective {
            cfg,
            main,
            helpers,
            spares,
            slices,
            block_norms: Vec::new(),
            stepped_on: threads,
            threads,
            trial,
            timed_since: None,
            choice: None,
            packed: false,
            pack_plans,
        })
    }

    /// The network's weights changed outside the optimiser's steps (restored from a file,
    /// say): the next step packs them again.
    pub fn weights_moved(&mut self) {
        self.packed = false;
    }

    /// The threads a step runs on when it is not timed (until the first trial has chosen,
    /// the most it may choose).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// `UpdateThreads::FasterOf`'s choice, once, when its trial has made it or changed it.
    pub fn take_choice(&mut self) -> Option<ThreadChoice> {
        self.choice.take()
    }

    /// Adds the gradient of the loss on the minibatch `rows` to the optimiser's buffer and
    /// takes its norm; returns the loss and its statistics. [`Objective::apply`] takes the
    /// optimiser's step from it.
    pub fn minibatch(&mut self, batch: &Batch, rows: &[i64]) -> LossStats {
        let threads = match &self.trial {
            Some(trial) => {
                self.timed_since = Some(Instant::now());
                trial.next_threads()
            }
            None => self.threads,
        };
        self.step(batch, rows, threads)
    }

    /// The optimiser's step from the gradient of the last [`Objective::minibatch`], on the
    /// threads that took it: Adam at learning rate `lr`, the gradient clipped to a norm of
    /// `max_grad_norm`. Returns the norm before clipping (not finite: the step was skipped,
    /// see [`Adam::rule`]).
    pub fn apply(&mut self, adam: &mut Adam, lr: f64, max_grad_norm: f64) -> f64 {
        let block_norms = std::mem::take(&mut self.block_norms);
        assert!(!block_norms.is_empty(), "a step follows a minibatch");
        let (norm, rule) = adam.rule(&block_norms, lr, max_grad_norm);
        let job = || Job::Apply(rule);
        let apply = |slice: &mut Slice| slice.apply(rule.as_ref());
        self.on_slices(self.stepped_on, job, apply, |reply| match reply {
            Reply::Done => (),
            _ => unreachable!("a step's part is answered when taken"),
        });
        // A skipped step leaves the weights, and their packing, as they were.
        if rule.is_some() {
            self.pack(self.stepped_on);
        }
        if let Some(started) = self.timed_since.take() {
            let trial = self.trial.as_mut().expect("a trial under way");
            if let Some(choice) = trial.record(started.elapsed()) {
                self.threads = choice.threads;
                self.choice = Some(choice);
            }
        }
        norm
    }

    /// [`Objective::minibatch`] on `threads` threads (at most the objective's): the gradient,
    /// its shares summed, and the squared norm of its blocks.
    fn step(&mut self, batch: &Batch, rows: &[i64], threads: usize) -> LossStats {
        let stats = self.gradient(batch, rows, threads);
        let norms = self.on_slices(
            threads,
            || Job::Sum,
            Slice::sum,
            |reply| match reply {
                Reply::Norms(norms) => norms,
                _ => unreachable!("a sum is answered with its norms"),
            },
        );
        self.block_norms = norms.concat();
        self.stepped_on = threads;
        stats
    }

    /// Packs every layer's weight as it is now, the layers dealt out over the threads a step
    /// on `threads` threads uses.
    fn pack(&mut self, threads: usize) {
        let helpers = self.helpers.in_use(threads);
        let plan = &self.pack_plans[helpers.len()];
        for (helper, layers) in helpers.iter_mut().zip(&plan[1..]) {
            helper.send(Job::Pack(Arc::clone(layers)));
        }
        self.main.pack(&plan[0]);
        for helper in helpers {
            match helper.finish() {
                Reply::Done => (),
                _ => unreachable!("packing is answered when done"),
            }
        }
        self.packed = true;
    }

    /// `here` on every slice of the optimiser's buffers in turn, but for those of the helpers
    /// a step on `threads` threads uses, which take theirs (as `job`) meanwhile; their
    /// results (read from a helper's reply by `answer`) in the slices' order.
    fn on_slices<T>(
        &mut self,
        threads: usize,
        job: impl Fn() -> Job,
        here: impl Fn(&mut Slice) -> T,
        answer: impl Fn(Reply) -> T,
    ) -> Vec<T> {
        let helpers = self.helpers.in_use(threads);
        for helper in helpers.iter_mut() {
            helper.send(job());
        }
        let first = here(&mut self.slices[0]);
        let rest: Vec<T> = self.slices[helpers.len() + 1..]
            .iter_mut()
            .map(&here)
            .collect();
        let mut results = vec![first];
        results.extend(helpers.iter_mut().map(|helper| answer(helper.finish())));
        results.extend(rest);
        results
    }

    /// The gradient of [`Objective::step`], its shares in their buffers.
    fn gradient(&mut self, batch: &Batch, rows: &[i64], threads: usize) -> LossStats {
        let depths = if self.cfg.algo == Algo::Ppo {
            1
        } else {
            self.cfg.depth + 1
        };
        assert!(!rows.is_empty(), "a minibatch needs rows");
        if !self.packed {
            self.pack(1);
        }
        let whole = Whole::of(&self.cfg, batch, rows);
        let pick = |rows: &[i64]| Pick {
            batch: batch.shallow_clone(),
            rows: rows.to_vec(),
            depths,
        };
        if let Helpers::Critic(critic) = &mut self.helpers
            && threads >= 2
        {
            critic.send(Job::Share(pick(rows), whole.clone()));
            let part = Rows::gather(batch, rows, depths);
            let mut stats = self.main.step(&self.cfg, &part, &whole, Share::Actor);
            stats.add(&critic.stats());
            return stats;
        }
        let helpers = self.helpers.in_use(threads);
        let share = rows.len().div_ceil(self.spares.len() + 1);
        let shares: Vec<&[i64]> = rows.chunks(share).collect();
        // Shares 1..=helpers go to the helpers, the rest (the first at least) stay here.
        let on_helpers = helpers.len().min(shares.len() - 1);
        for (helper, rows) in helpers.iter_mut().zip(&shares[1..=on_helpers]) {
            helper.send(Job::Share(pick(rows), whole.clone()));
        }
        let here = std::iter::once(0).chain(on_helpers + 1..shares.len());
        let mut stats: Vec<(usize, LossStats)> = here
            .map(|i| {
                let part = Rows::gather(batch, shares[i], depths);
                self.main.direct(i);
                let share = Share::Rows { first: i == 0 };
                (i, self.main.step(&self.cfg, &part, &whole, share))
            })
            .collect();
        self.main.direct(0);
        for (i, helper) in helpers[..on_helpers].iter_mut().enumerate() {
            stats.push((i + 1, helper.stats()));
        }
        // In the shares' order, whoever took them.
        stats.sort_by_key(|(i, _)| *i);
        let mut sum = LossStats::default();
        for (_, s) in &stats {
            sum.add(s);
        }
        sum
    }
}

/// How many abstract states a step unrolls (V): ŝ⁰ … ŝ^{d−1}, whose heads carry PTN's terms,
/// and for PPN also ŝ^d, read only by Eq. (1)'s extra value term.
fn unrolled_states(cfg: &LossConfig) -> usize {
    if cfg.algo == Algo::Ppn {
        cfg.depth + 1
    } else {
        cfg.depth
    }
}

/// The sizes of one minibatch's pass: M rows, V states.
#[derive(Clone, Copy)]
struct TreeShape {
    rows: usize,
    states: usize,
    latent: usize,
    act_dim: usize,
}

/// The forward pass over one minibatch, kept for the backward pass. Every depth's rows are
/// stacked depth-major (row `i·M + j` is row j at depth i), so that each head runs once.
struct TreePass {
    shape: TreeShape,
    encoded: MlpPass,
    /// ŝ⁰, the encoder's output projected onto the unit sphere, and the norms it divided by.
    s0: Mat,
    encoder_norms: Vec<f32>,
    /// `ŝ^{i+1} = f_tr(ŝ^i, a_{t+i})` for i < V − 1.
    transitions: Vec<Transition>,
    /// `a_{t+i}` for i < d: what the policy is scored on and the reward head reads.
    head_actions: Vec<f32>,
    /// The policy and reward heads on ŝ⁰ … ŝ^{d−1}, the value head on all V states.
    policy: MlpPass,
    value: MlpPass,
    reward: MlpPass,
}

impl TreePass {
    fn heads(&self) -> HeadOutputs<'_> {
        HeadOutputs {
            mean: &self.policy.out.data,
            action: &self.head_actions,
            value: &self.value.out.data,
            reward: &self.reward.out.data,
        }
    }
}

/// What the per-row losses read of a [`TreePass`], depth-major: `[d·M, act_dim]` policy
/// means and actions, V·M values and d·M rewards.
struct HeadOutputs<'a> {
    mean: &'a [f32],
    action: &'a [f32],
    value: &'a [f32],
    reward: &'a [f32],
}

/// The loss's gradient on each output of [`HeadOutputs`] and on log σ: what the backward
/// pass starts from.
struct HeadGrads {
    mean: Vec<f32>,
    value: Vec<f32>,
    reward: Vec<f32>,
    log_std: Vec<f32>,
}

impl TreeLayers {
    /// The network's forward pass as [`crate::loss::tree_loss`] runs it through
    /// [`ptn_model::networks::TreeNet`]: ŝ⁰ = f_enc(x) on the unit sphere, V − 1 transitions
    /// along the actions taken, then the heads on all depths at once.
    fn forward(&self, input: &Rows, cfg: &LossConfig) -> TreePass {
        let (d, states_count) = (cfg.depth, unrolled_states(cfg));
        let (m, act_dim) = (input.len, input.act_dim);
        let encoded = self.encoder.forward(input.obs.clone());
        let latent = encoded.out.cols;
        let mut s0 = encoded.out.clone();
        let encoder_norms = unit_rows(&mut s0);
        let mut transitions: Vec<Transition> = Vec::with_capacity(states_count - 1);
        for i in 0..states_count - 1 {
            let from = transitions.last().map_or(&s0, |t| &t.next);
            let pass = self.transition(from, &input.actions[i], act_dim);
            transitions.push(pass);
        }
        let mut all_states = Vec::with_capacity(states_count * m * latent);
        for state in std::iter::once(&s0).chain(transitions.iter().map(|t| &t.next)) {
            all_states.extend_from_slice(&state.data);
        }
        let all_states = Mat::new(all_states, latent);
        let head_states = all_states.row_block(0, d * m);
        let head_actions: Vec<f32> = input.actions[..d].concat();
        let policy = self.policy.forward(Mat::new(head_states.to_vec(), latent));
        let reward = self
            .reward
            .forward(side_by_side(head_states, latent, &head_actions, act_dim));
        let value = self.value.forward(all_states);
        TreePass {
            shape: TreeShape {
                rows: m,
                states: states_count,
                latent,
                act_dim,
            },
            encoded,
            s0,
            encoder_norms,
            transitions,
            head_actions,
            policy,
            value,
            reward,
        }
    }

    /// Accumulates the parameters' gradients from the heads' ones: back through the heads to
    /// the states of every depth, then through the transitions deepest first (ŝ^i collects
    /// its heads' gradient and ŝ^{i+1}'s through f_tr), then through the unit projection
    /// into the encoder.
    fn backward(&mut self, pass: &TreePass, grads: HeadGrads) {
        let TreeShape {
            rows: m,
            states,
            latent,
            act_dim,
            ..
        } = pass.shape;
        // ŝ⁰ … ŝ^{d−1} through the policy and the reward head (which read `[ŝ | a]`), then
        // every state through the value head.
        let mut d_head_states = self
            .policy
            .backward(&pass.policy, Mat::new(grads.mean, act_dim), true)
            .expect("asked for");
        d_head_states.add_left_columns(
            &self
                .reward
                .backward(&pass.reward, Mat::new(grads.reward, 1), true)
                .expect("asked for"),
        );
        let mut d_states = self
            .value
            .backward(&pass.value, Mat::new(grads.value, 1), true)
            .expect("asked for");
        d_states.add_from_row(0, &d_head_states.data);
        let mut d_state = Mat::new(d_states.row_block((states - 1) * m, m).to_vec(), latent);
        for i in (1..states).rev() {
            d_state = self.transition_backward(&pass.transitions[i - 1], &d_state);
            d_state.add(d_states.row_block((i - 1) * m, m));
        }
        let d_encoded = through_unit_rows(&d_state, &pass.s0, &pass.encoder_norms);
        self.encoder.backward(&pass.encoded, d_encoded, false);
    }
}

/// The per-row terms of a minibatch under way: what they read and what they have summed so
/// far (the loss and its statistics in `stats`, the gradients in `grads`).
struct TreeTerms<'a> {
    cfg: &'a LossConfig,
    input: &'a Rows,
    heads: &'a HeadOutputs<'a>,
    gaussian: Gaussian<'a>,
    grads: HeadGrads,
    stats: LossStats,
}

/// [`crate::loss::tree_loss`]'s per-row terms on the heads' outputs and their gradients. Row
/// j at depth i weighs `β_i·mask/present_i`, present_i being the rows with a depth-i term
/// (at least 1), so that the sum is `Σ_i β_i (L^{i,π} + α_v L^{i,v} + α_r L^{i,r})` with
/// β₀ = d for PTN, masked rows out of each depth's mean, and PPN's Eq. (1) value term at
/// depth d without β.
fn tree_terms(
    cfg: &LossConfig,
    input: &Rows,
    heads: &HeadOutputs,
    log_std: &[f32],
    whole: &Whole,
    first: bool,
) -> (LossStats, HeadGrads) {
    let (d, m, states_count) = (cfg.depth, input.len, unrolled_states(cfg));
    let gaussian = Gaussian::new(log_std);
    let stats = LossStats {
        policy: vec![0.0; d],
        value: vec![0.0; states_count],
        reward: vec![0.0; d],
        entropy: if first { gaussian.entropy as f64 } else { 0.0 },
        ..LossStats::default()
    };
    let grads = HeadGrads {
        mean: vec![0.0; heads.mean.len()],
        value: vec![0.0; heads.value.len()],
        reward: vec![0.0; heads.reward.len()],
        log_std: vec![0.0; log_std.len()],
    };
    let mut terms = TreeTerms {
        cfg,
        input,
        heads,
        gaussian,
        grads,
        stats,
    };
    for (i, present) in whole.present.iter().enumerate() {
        let beta = if cfg.algo == Algo::Ptn && i == 0 {
            d as f32
        } else {
            1.0
        };
        for j in 0..m {
            let share = input.target(i, j, columns::MASK) / present;
            terms.row(i, j, share, beta * share);
        }
    }
    (terms.stats, terms.grads)
}

impl TreeTerms<'_> {
    /// Row j at depth i: the grounded-clipped value loss (Eq. 3, Huber), and below depth d
    /// the policy and reward terms; `share` = mask/present_i weighs the logged per-depth
    /// means, `weight` = β_i·share the loss.
    fn row(&mut self, i: usize, j: usize, share: f32, weight: f32) {
        let (cfg, input) = (self.cfg, self.input);
        let k = i * input.len + j;
        let t = |c| input.target(i, j, c);
        let (v_loss, dv) = clipped_huber(
            self.heads.value[k],
            t(columns::OLD_VALUE),
            t(columns::RETURN),
            cfg.clip_epsilon as f32,
        );
        self.grads.value[k] = weight * cfg.value_coef as f32 * dv;
        self.stats.value[i] += (share * v_loss) as f64;
        let mut row = cfg.value_coef as f32 * v_loss;
        if i < cfg.depth {
            row += self.head_terms(i, j, share, weight);
        }
        self.stats.total += (weight * row) as f64;
    }

    /// Row j's policy term at depth i (Eq. 2 with the entropy bonus) and its grounded-clipped
    /// reward loss (Eq. 4, Huber); returns `L^π + α_r·L^r`.
    fn head_terms(&mut self, i: usize, j: usize, share: f32, weight: f32) -> f32 {
        let (cfg, input) = (self.cfg, self.input);
        let (eps, entropy_coef) = (cfg.clip_epsilon as f32, cfg.entropy_coef as f32);
        let k = i * input.len + j;
        let t = |c| input.target(i, j, c);
        let rows = k * input.act_dim..(k + 1) * input.act_dim;
        let surrogate = self.gaussian.surrogate_row(
            &self.heads.action[rows.clone()],
            &self.heads.mean[rows.clone()],
            t(columns::OLD_LOG_PROB),
            t(columns::ADVANTAGE),
            eps,
            weight * 0.5,
            &mut self.grads.mean[rows],
            &mut self.grads.log_std,
        );
        let p_loss = 0.5 * surrogate.loss - entropy_coef * self.gaussian.entropy;
        for g in &mut self.grads.log_std {
            *g -= weight * entropy_coef;
        }
        let (r_loss, dr) = clipped_huber(
            self.heads.reward[k],
            t(columns::OLD_REWARD),
            t(columns::REWARD),
            eps,
        );
        self.grads.reward[k] = weight * cfg.reward_coef as f32 * dr;
        self.stats.policy[i] += (share * p_loss) as f64;
        self.stats.reward[i] += (share * r_loss) as f64;
        if i == 0 {
            self.stats.approx_kl += (share * surrogate.approx_kl) as f64;
            self.stats.clip_fraction += (share * surrogate.clipped) as f64;
        }
        p_loss + cfg.reward_coef as f32 * r_loss
    }
}

/// [`crate::loss::tree_loss`]'s terms of the rows `input` and their gradient: the forward
/// pass, the per-row terms with their gradients on the heads' outputs, then the backward pass
/// from those.
fn tree_step(
    net: &mut TreeLayers,
    log_std: &Tensor,
    log_std_grad: &mut Tensor,
    cfg: &LossConfig,
    input: &Rows,
    whole: &Whole,
    first: bool,
) -> LossStats {
    let pass = net.forward(input, cfg);
    let log_std_values = values(log_std).to_vec();
    let (stats, grads) = tree_terms(cfg, input, &pass.heads(), &log_std_values, whole, first);
    for (g, d) in values_mut(log_std_grad).iter_mut().zip(&grads.log_std) {
        *g += d;
    }
    net.backward(&pass, grads);
    stats
}

/// [`crate::loss::ppo_loss`]'s policy terms of the rows `input` (the clipped surrogate and the
/// entropy bonus) and their gradient on the actor and log σ.
fn ppo_policy_step(
    actor: &mut Mlp,
    log_std: &Tensor,
    log_std_grad: &mut Tensor,
    cfg: &LossConfig,
    input: &Rows,
    whole: &Whole,
) -> LossStats {
    let (m, act_dim) = (input.len, input.act_dim);
    let eps = cfg.clip_epsilon as f32;
    let pass = actor.forward(input.obs.clone());
    let log_std_values = values(log_std).to_vec();
    let gaussian = Gaussian::new(&log_std_values);
    let means = &pass.out.data;
    let mut d_mean = vec![0f32; m * act_dim];
    let mut d_log_std = vec![-(cfg.entropy_coef as f32); act_dim];
    let (mut policy, mut kl, mut clipped) = (0.0f64, 0.0f64, 0.0f64);
    let share = 1.0 / whole.present[0];
    for k in 0..m {
        let t = |c| input.target(0, k, c);
        let rows = k * act_dim..(k + 1) * act_dim;
        let surrogate = gaussian.surrogate_row(
            &input.actions[0][rows.clone()],
            &means[rows.clone()],
            t(columns::OLD_LOG_PROB),
            t(columns::ADVANTAGE),
            eps,
            share,
            &mut d_mean[rows],
            &mut d_log_std,
        );
        policy += (share * surrogate.loss) as f64;
        kl += (share * surrogate.approx_kl) as f64;
        clipped += (share * surrogate.clipped) as f64;
    }
    for (g, d) in values_mut(log_std_grad).iter_mut().zip(&d_log_std) {
        *g += d;
    }
    actor.backward(&pass, Mat::new(d_mean, act_dim), false);
    let entropy = gaussian.entropy as f64;
    LossStats {
        total: policy - cfg.entropy_coef * entropy,
        policy: vec![policy],
        value: vec![0.0],
        reward: vec![],
        entropy,
        approx_kl: kl,
        clip_fraction: clipped,
    }
}

/// [`crate::loss::ppo_loss`]'s value terms of the rows `input` and their gradient on the
/// critic.
fn ppo_value_step(critic: &mut Mlp, cfg: &LossConfig, input: &Rows, whole: &Whole) -> LossStats {
    let eps = cfg.clip_epsilon as f32;
    let pass = critic.forward(input.obs.clone());
    let value_out = &pass.out.data;
    let share = 1.0 / whole.present[0];
    let mut d_value = vec![0f32; input.len];
    let mut value = 0.0f64;
    for (k, d) in d_value.iter_mut().enumerate() {
        let t = |c| input.target(0, k, c);
        let (v_loss, dv) =
            clipped_square(value_out[k], t(columns::OLD_VALUE), t(columns::RETURN), eps);
        *d = share * cfg.value_coef as f32 * dv;
        value += (share * v_loss) as f64;
    }
    critic.backward(&pass, Mat::new(d_value, 1), false);
    LossStats {
        total: cfg.value_coef * value,
        policy: vec![0.0],
        value: vec![value],
        reward: vec![],
        ..LossStats::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::{Samples, masked_mean, policy_term, ppo_loss, tree_loss};
    use ptn_model::networks::{Model, TreeNet, gaussian_entropy, gaussian_log_prob};
    use tch::Device;

    /// A random network and a 48-step batch of 2 environments with episode ends, as the
    /// learner builds it; rows drawn with repeats.
    fn fixture(
        algo: Algo,
        depth: usize,
        entropy_coef: f64,
    ) -> (nn::VarStore, Model, Batch, LossConfig) {
        // libtorch's generator is global: tests building fixtures beside each other take
        // turns, so that each fixture is the seed's.
        static DRAWING: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _turn = DRAWING.lock().unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(11);
        let (n, obs_dim, act_dim, envs) = (48usize, 5usize, 2usize, 2usize);
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Model::new(&vs.root(), algo, obs_dim, act_dim, 16, 8);
        tch::no_grad(|| {
            vs.variables()
                .get_mut("log_std")
                .expect("has log_std")
                .copy_(&Tensor::from_slice(&[-0.3f32, 0.2]))
        });
        let random = |len: usize, scale: f64| {
            Vec::<f32>::try_from(Tensor::randn([len as i64], (Kind::Float, Device::Cpu)) * scale)
                .unwrap()
        };
        let terminated: Vec<bool> = (0..n).map(|k| k % 13 == 5).collect();
        let truncated: Vec<bool> = (0..n).map(|k| k % 17 == 9).collect();
        let masks = crate::targets::lookahead_masks(&terminated, &truncated, envs, depth);
        let (actions, adv, ret, rew, old_v, old_r) = (
            random(n * act_dim, 1.0),
            random(n, 1.0),
            random(n, 1.0),
            random(n, 0.5),
            random(n, 1.0),
            random(n, 0.5),
        );
        // Old log-probabilities near the current ones, so that ratios fall on both sides of
        // the clip range.
        let obs = Tensor::randn([n as i64, obs_dim as i64], (Kind::Float, Device::Cpu));
        let current = tch::no_grad(|| {
            gaussian_log_prob(
                &Tensor::from_slice(&actions).view([n as i64, act_dim as i64]),
                &model.policy_mean(&obs),
                model.log_std(),
            )
        });
        let old_logp: Vec<f32> = Vec::<f32>::try_from(current)
            .unwrap()
            .iter()
            .zip(random(n, 0.25))
            .map(|(c, noise)| c + noise)
            .collect();
        let batch = Batch::new(Samples {
            obs,
            actions: &actions,
            advantages: &adv,
            returns: &ret,
            rewards: &rew,
            old_log_probs: &old_logp,
            old_values: &old_v,
            old_rewards: &old_r,
            masks: &masks,
            num_envs: envs,
        });
        let cfg = LossConfig {
            algo,
            depth,
            clip_epsilon: 0.2,
            value_coef: 0.5,
            reward_coef: 0.7,
            entropy_coef,
        };
        (vs, model, batch, cfg)
    }

    #[test]
    fn a_transpose_into_a_kept_buffer_fits_it_to_each_size() {
        // One buffer throughout, as a layer keeps it: each size after another's.
        let mut t = vec![-1.0; 7];
        for (rows, cols) in [(64, 128), (17, 3), (1, 40), (33, 16), (0, 5)] {
            let x: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            transpose_into(&x, rows, cols, &mut t);
            assert_eq!(t.len(), x.len());
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        t[c * rows + r],
                        x[r * cols + c],
                        "{rows} × {cols} at {r}, {c}"
                    );
                }
            }
        }
    }

    /// On one, two and three threads (PTN's and PPN's three with unequal shares of the 40
    /// rows; PPO's actor and critic on two of them), and on the second minibatch too, after
    /// an optimiser step (the helpers' buffers start it at zero again, and every thread reads
    /// the weights as the step moved them).
    #[test]
    fn gradients_match_libtorch_autograd() {
        for (algo, depth, entropy_coef) in [
            (Algo::Ptn, 1, 0.0),
            (Algo::Ptn, 2, 0.01),
            (Algo::Ptn, 3, 0.0),
            (Algo::Ppn, 2, 0.01),
            (Algo::Ppo, 0, 0.01),
        ] {
            for (threads, minibatch) in [(1, 0), (2, 0), (2, 1), (3, 0)] {
                let case = format!("{algo} d={depth}, {threads} threads, minibatch {minibatch}");
                assert_objective_matches_autograd(
                    algo,
                    depth,
                    entropy_coef,
                    threads,
                    minibatch,
                    &case,
                );
            }
        }
    }

    fn assert_objective_matches_autograd(
        algo: Algo,
        depth: usize,
        entropy_coef: f64,
        threads: usize,
        minibatch: usize,
        case: &str,
    ) {
        let (vs, model, batch, cfg) = fixture(algo, depth, entropy_coef);
        let mut adam = Adam::new(&vs, 1e-5);
        let threads = UpdateThreads::Exactly(threads);
        let mut objective = Objective::new(&vs, &adam, cfg, threads).unwrap();
        let rows = minibatch_rows();
        let before = sorted_weights(&vs);
        for _ in 0..minibatch {
            objective.minibatch(&batch, &rows);
            objective.apply(&mut adam, 1e-3, 0.5);
        }
        assert_eq!(
            sorted_weights(&vs) == before,
            minibatch == 0,
            "{case}: the weights move with each optimiser step"
        );
        let rows_t = Tensor::from_slice(&rows);
        let reference = match &model {
            Model::Tree(net) => tree_loss(net, &batch, &rows_t, &cfg),
            Model::Ppo(net) => ppo_loss(net, &batch, &rows_t, &cfg),
        };
        reference.total.backward();
        let want = reference.stats();
        let got = objective.minibatch(&batch, &rows);
        let close = |a: f64, b: f64, what: &str| {
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "{case} {what}: {a} vs {b}"
            );
        };
        assert!(
            want.clip_fraction > 0.2 && want.clip_fraction < 0.8,
            "{case}: both sides of the clip range are exercised ({})",
            want.clip_fraction
        );
        close(got.total, want.total, "total");
        close(got.entropy, want.entropy, "entropy");
        close(got.approx_kl, want.approx_kl, "approx KL");
        close(got.clip_fraction, want.clip_fraction, "clip fraction");
        for (what, g, w) in [
            ("policy", &got.policy, &want.policy),
            ("value", &got.value, &want.value),
            ("reward", &got.reward, &want.reward),
        ] {
            assert_eq!(g.len(), w.len(), "{case} {what}");
            for (a, b) in g.iter().zip(w) {
                close(*a, *b, what);
            }
        }
        assert_gradients_match(&vs, &adam, case);
    }

    /// The layers keep their weights packed from one optimiser step to the next: a change
    /// made outside the steps (a restore) reaches every thread's gradient once the objective
    /// is told of it.
    #[test]
    fn weights_changed_outside_the_optimiser_are_read_once_told() {
        for (algo, depth) in [(Algo::Ptn, 2), (Algo::Ppo, 0)] {
            let case = format!("{algo} d={depth}");
            let (vs, model, batch, cfg) = fixture(algo, depth, 0.01);
            let mut adam = Adam::new(&vs, 1e-5);
            let threads = UpdateThreads::Exactly(2);
            let mut objective = Objective::new(&vs, &adam, cfg, threads).unwrap();
            let rows = minibatch_rows();
            let before = objective.minibatch(&batch, &rows).total;
            adam.zero_grad();
            tch::no_grad(|| {
                for var in vs.variables().values() {
                    var.shallow_clone().copy_(&(var * 0.9));
                }
            });
            objective.weights_moved();
            let got = objective.minibatch(&batch, &rows).total;
            let rows_t = Tensor::from_slice(&rows);
            let reference = match &model {
                Model::Tree(net) => tree_loss(net, &batch, &rows_t, &cfg),
                Model::Ppo(net) => ppo_loss(net, &batch, &rows_t, &cfg),
            };
            reference.total.backward();
            let want = reference.stats().total;
            assert!(
                (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "{case}: {got} vs {want}"
            );
            assert!(
                (before - want).abs() > 1e-3 * (1.0 + want.abs()),
                "{case}: the change moves the loss ({before} → {want})"
            );
            assert_gradients_match(&vs, &adam, &case);
        }
    }

    /// PTN's and PPN's threads share a minibatch's rows, not its arithmetic: the summed
    /// gradient and the loss are the one-thread ones up to the order of float additions.
    /// PPO's threads take its actor and its critic, whose arithmetic is the one thread's.
    #[test]
    fn two_threads_give_the_one_thread_step() {
        for (algo, depth, entropy_coef) in TREE_CASES.into_iter().chain([(Algo::Ppo, 0, 0.01)]) {
            // One network for both: the fixture's draws come from libtorch's global generator,
            // which tests running beside this one draw from too.
            let (vs, _model, batch, cfg) = fixture(algo, depth, entropy_coef);
            let mut adam = Adam::new(&vs, 1e-5);
            let mut step = |threads: usize, rows: &[i64]| {
                adam.zero_grad();
                let threads = UpdateThreads::Exactly(threads);
                let mut objective = Objective::new(&vs, &adam, cfg, threads).unwrap();
                let stats = objective.minibatch(&batch, rows);
                (stats, floats(&adam.gradients()))
            };
            // A whole minibatch, and a single row: fewer rows than threads.
            for rows in [minibatch_rows(), vec![7]] {
                let ((one, one_grads), (two, two_grads)) = (step(1, &rows), step(2, &rows));
                let case = format!("{algo} d={depth}, {} rows", rows.len());
                assert_close(&two_grads, &one_grads, REORDERED, &case);
                if algo == Algo::Ppo {
                    assert_eq!(two_grads, one_grads, "{case}: the same gradient");
                    assert_eq!(two.total, one.total, "{case}: the same loss");
                }
                assert!(one_grads.iter().any(|g| *g != 0.0), "{case}: a gradient");
                let lists =
                    |s: &LossStats| [s.policy.clone(), s.value.clone(), s.reward.clone()].concat();
                let pairs = [
                    (two.total, one.total, "total"),
                    (two.entropy, one.entropy, "entropy"),
                    (two.approx_kl, one.approx_kl, "approx KL"),
                    (two.clip_fraction, one.clip_fraction, "clip fraction"),
                ]
                .into_iter()
                .chain(
                    lists(&two)
                        .into_iter()
                        .zip(lists(&one))
                        .map(|(a, b)| (a, b, "per depth")),
                );
                assert_eq!(lists(&two).len(), lists(&one).len(), "{case}");
                for (got, want, what) in pairs {
                    assert!(
                        (got - want).abs() <= f64::from(REORDERED) * (1.0 + want.abs()),
                        "{case} {what}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_timed_choice_of_threads_changes_no_float_and_keeps_its_choice() {
        use crate::thread_trial::FIRST_STEPS;
        for (algo, depth) in [(Algo::Ptn, 2), (Algo::Ppn, 2), (Algo::Ppo, 0)] {
            let (vs, _model, batch, cfg) = fixture(algo, depth, 0.01);
            let mut adam = Adam::new(&vs, 1e-5);
            let objective = |threads| Objective::new(&vs, &adam, cfg, threads).unwrap();
            let (mut two, mut one) = (
                objective(UpdateThreads::Exactly(2)),
                objective(UpdateThreads::Exactly(1)),
            );
            let mut timed = objective(UpdateThreads::FasterOf(2));
            let rows = minibatch_rows();
            // Each step's optimiser step at learning rate 0 keeps the weights, so every step
            // takes the same gradient; the trial times a step up to the end of its apply.
            let mut step = |objective: &mut Objective| {
                adam.zero_grad();
                let stats = objective.minibatch(&batch, &rows);
                let got = (floats(&adam.gradients()), stats.total, stats.entropy);
                let chosen_early = objective.take_choice();
                objective.apply(&mut adam, 0.0, f64::INFINITY);
                assert!(chosen_early.is_none(), "a choice before the step's apply");
                got
            };
            // Two threads take turns with one (the calling thread alone taking both shares):
            // every step gives what two threads give, float for float.
            let want = step(&mut two);
            assert_close(
                &step(&mut one).0,
                &want.0,
                REORDERED,
                &format!("{algo}: one share"),
            );
            for k in 1..=FIRST_STEPS + 1 {
                assert!(
                    step(&mut timed) == want,
                    "{algo} step {k}: not two threads' floats"
                );
                let choice = timed.take_choice();
                assert_eq!(
                    choice.is_some(),
                    k == FIRST_STEPS,
                    "{algo}: chose after step {k}?"
                );
                if let Some(choice) = choice {
                    assert_eq!(timed.threads(), choice.threads, "{algo}: keeps its choice");
                    assert!([1, 2].contains(&choice.threads), "{choice:?}");
                    assert!(choice.medians.iter().all(|&(_, ms)| ms > 0.0), "{choice:?}");
                }
            }
        }
    }

    /// The optimiser's step is shared out by slices of its buffers: whether a step takes them
    /// on one thread or two, it lands on the same weights, float for float.
    #[test]
    fn whole_steps_land_on_the_same_weights_on_one_thread_or_two() {
        use crate::thread_trial::FIRST_STEPS;
        let (two, timed, one) = (
            UpdateThreads::Exactly(2),
            UpdateThreads::FasterOf(2),
            UpdateThreads::Exactly(1),
        );
        // The timed objective's first steps take turns on one thread and two; PPO's threads
        // split no rows, so one thread gives its two threads' floats too.
        let cases = [
            (Algo::Ptn, 2, timed),
            (Algo::Ppn, 2, timed),
            (Algo::Ppo, 0, timed),
            (Algo::Ppo, 0, one),
        ];
        for (algo, depth, other) in cases {
            // One fixture for both runs, each starting from its first weights: a second
            // fixture could draw other values, libtorch's generator being shared with tests
            // running beside this one.
            let (vs, _model, batch, cfg) = fixture(algo, depth, 0.01);
            let start: Vec<(String, Tensor)> = vs
                .variables()
                .into_iter()
                .map(|(name, var)| (name, var.detach().copy()))
                .collect();
            let run = |threads| {
                let vars = vs.variables();
                tch::no_grad(|| {
                    for (name, values) in &start {
                        vars[name].shallow_clone().copy_(values);
                    }
                });
                let mut adam = Adam::new(&vs, 1e-5);
                let mut objective = Objective::new(&vs, &adam, cfg, threads).unwrap();
                let rows = minibatch_rows();
                let mut weights = vec![sorted_weights(&vs)];
                for _ in 0..FIRST_STEPS + 2 {
                    objective.minibatch(&batch, &rows);
                    let norm = objective.apply(&mut adam, 1e-3, 0.5);
                    assert!(norm > 0.0, "{algo}: a gradient");
                    weights.push(sorted_weights(&vs));
                }
                weights
            };
            let (want, got) = (run(two), run(other));
            assert!(
                want.windows(2).all(|w| w[0] != w[1]),
                "{algo}: every step moves"
            );
            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    g == w,
                    "{algo} with {other:?}, step {k}: not two threads' weights"
                );
            }
        }
    }

    /// Every variable's values, in the order of their names.
    fn sorted_weights(vs: &nn::VarStore) -> Vec<f32> {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars.iter().flat_map(|(_, var)| floats(var)).collect()
    }

    /// How far shares' summed gradient (and loss) may stray from one thread's over the
    /// minibatch whole, relative to the largest: the same f32 terms added in another order,
    /// which moves a sum by some ulps of its largest terms (1.2e-6 seen on one fixture).
    const REORDERED: f32 = 1e-5;

    /// The PTN/PPN cases every test runs: (algo, d, entropy coefficient).
    const TREE_CASES: [(Algo, usize, f64); 4] = [
        (Algo::Ptn, 1, 0.0),
        (Algo::Ptn, 2, 0.01),
        (Algo::Ptn, 3, 0.0),
        (Algo::Ppn, 2, 0.01),
    ];

    /// The minibatch every test draws: 40 of the 48 rows, with repeats.
    fn minibatch_rows() -> Vec<i64> {
        (0..40).map(|k| (k * 7 + 3) % 48).collect()
    }

    /// Every variable's gradient in `adam`'s buffer against the one libtorch's backward
    /// left on it (none: zero), to 2e-4 of the largest.
    fn assert_gradients_match(vs: &nn::VarStore, adam: &Adam, case: &str) {
        for (name, var) in vs.variables() {
            let want = var.grad();
            let want: Vec<f32> = if want.defined() {
                Vec::try_from(want.view([-1])).unwrap()
            } else {
                vec![0.0; var.numel()]
            };
            let got: Vec<f32> = Vec::try_from(adam.gradient(&name).unwrap().view([-1])).unwrap();
            assert_close(&got, &want, 2e-4, &format!("{case} {name}"));
        }
    }

    /// `got` against `want` elementwise, to `tolerance` of the largest `want` (at least 1e-3).
    fn assert_close(got: &[f32], want: &[f32], tolerance: f32, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        let scale = want.iter().fold(0f32, |a, b| a.max(b.abs())).max(1e-3);
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() <= tolerance * scale,
                "{what}: {g} vs {w} (largest {scale})"
            );
        }
    }

    fn floats(t: &Tensor) -> Vec<f32> {
        Vec::try_from(t.detach().contiguous().view([-1])).unwrap()
    }

    /// A `[rows, cols]` tensor of `data`.
    fn matrix(data: &[f32], cols: usize) -> Tensor {
        Tensor::from_slice(data).view([(data.len() / cols) as i64, cols as i64])
    }

    /// A PTN/PPN fixture seen both ways: libtorch's [`TreeNet`] and the hand-written layers
    /// over the same variables, with the minibatch's rows gathered.
    struct TreeCase {
        vs: nn::VarStore,
        model: Model,
        adam: Adam,
        layers: TreeLayers,
        input: Rows,
        whole: Whole,
        cfg: LossConfig,
    }

    impl TreeCase {
        fn new(algo: Algo, depth: usize, entropy_coef: f64) -> TreeCase {
            let (vs, model, batch, cfg) = fixture(algo, depth, entropy_coef);
            let adam = Adam::new(&vs, 1e-5);
            let mut objective = Objective::new(&vs, &adam, cfg, UpdateThreads::Exactly(1)).unwrap();
            objective.pack(1);
            let Layers::Tree(layers) = objective.main.layers else {
                unreachable!("a tree algorithm")
            };
            let input = Rows::gather(&batch, &minibatch_rows(), depth + 1);
            let whole = Whole::of(&cfg, &batch, &minibatch_rows());
            TreeCase {
                vs,
                model,
                adam,
                layers,
                input,
                whole,
                cfg,
            }
        }

        fn net(&self) -> &TreeNet {
            match &self.model {
                Model::Tree(net) => net,
                Model::Ppo(_) => unreachable!("a tree algorithm"),
            }
        }

        fn action(&self, depth: usize) -> Tensor {
            matrix(&self.input.actions[depth], self.input.act_dim)
        }

        /// The forward pass through libtorch (recording for autograd unless under
        /// `no_grad`): ŝ⁰ … ŝ^{V−1}, and the heads stacked as [`TreePass`] stacks them.
        fn libtorch_forward(&self) -> (Vec<Tensor>, [Tensor; 3]) {
            let net = self.net();
            let d = self.cfg.depth;
            let obs = &self.input.obs;
            let mut states = vec![net.encode(&matrix(&obs.data, obs.cols))];
            for i in 0..unrolled_states(&self.cfg) - 1 {
                let next = net.transition(&states[i], &self.action(i));
                states.push(next);
            }
            let head_states = Tensor::cat(&states[..d], 0);
            let head_actions = Tensor::cat(&(0..d).map(|i| self.action(i)).collect::<Vec<_>>(), 0);
            let heads = [
                net.policy_mean(&head_states),
                net.value(&Tensor::cat(&states, 0)),
                net.reward(&head_states, &head_actions),
            ];
            (states, heads)
        }
    }

    #[test]
    fn forward_matches_the_libtorch_network() {
        for (algo, depth, entropy_coef) in TREE_CASES {
            let case = TreeCase::new(algo, depth, entropy_coef);
            let what = format!("{algo} d={depth}");
            let (pass, (states, heads)) = tch::no_grad(|| {
                (
                    case.layers.forward(&case.input, &case.cfg),
                    case.libtorch_forward(),
                )
            });
            assert_eq!(pass.transitions.len() + 1, states.len(), "{what}");
            let got_states =
                std::iter::once(&pass.s0).chain(pass.transitions.iter().map(|t| &t.next));
            for (i, (got, want)) in got_states.zip(&states).enumerate() {
                assert_close(&got.data, &floats(want), 1e-5, &format!("{what} ŝ{i}"));
            }
            for (name, got, want) in [
                ("policy", &pass.policy.out, &heads[0]),
                ("value", &pass.value.out, &heads[1]),
                ("reward", &pass.reward.out, &heads[2]),
            ] {
                assert_close(&got.data, &floats(want), 1e-5, &format!("{what} {name}"));
            }
        }
    }

    /// [`crate::loss::tree_loss`]'s objective on given head outputs, stated as the paper
    /// writes it — per-depth masked means, `Σ_i β_i (L^{i,π} + α_v L^{i,v} + α_r L^{i,r})`
    /// plus PPN's depth-d value term — rather than as per-row weights.
    fn libtorch_terms(case: &TreeCase, heads: &[Tensor; 3], log_std: &Tensor) -> Tensor {
        let (cfg, m) = (&case.cfg, case.input.len as i64);
        let eps = cfg.clip_epsilon;
        let mut total = Tensor::zeros([], (Kind::Float, Device::Cpu));
        for i in 0..unrolled_states(cfg) {
            let targets = matrix(&case.input.targets[i], columns::COUNT);
            let column = |c: usize| targets.select(1, c as i64);
            let at = |x: &Tensor| x.narrow(0, i as i64 * m, m);
            let mean = |x: &Tensor| masked_mean(x, &column(columns::MASK));
            let value = crate::loss::clipped_huber(
                &at(&heads[1]),
                &column(columns::OLD_VALUE),
                &column(columns::RETURN),
                eps,
            );
            if i == cfg.depth {
                total += mean(&value) * cfg.value_coef;
                continue;
            }
            let log_ratio = gaussian_log_prob(&case.action(i), &at(&heads[0]), log_std)
                - column(columns::OLD_LOG_PROB);
            let policy = policy_term(&log_ratio.exp(), &column(columns::ADVANTAGE), eps)
                - gaussian_entropy(log_std) * cfg.entropy_coef;
            let reward = crate::loss::clipped_huber(
                &at(&heads[2]),
                &column(columns::OLD_REWARD),
                &column(columns::REWARD),
                eps,
            );
            let beta = if cfg.algo == Algo::Ptn && i == 0 {
                cfg.depth as f64
            } else {
                1.0
            };
            let depth_terms =
                mean(&policy) + mean(&value) * cfg.value_coef + mean(&reward) * cfg.reward_coef;
            total += depth_terms * beta;
        }
        total
    }

    #[test]
    fn per_row_terms_give_the_head_gradients_of_libtorch_autograd() {
        for (algo, depth, entropy_coef) in TREE_CASES {
            let case = TreeCase::new(algo, depth, entropy_coef);
            let what = format!("{algo} d={depth}");
            let (_, heads) = tch::no_grad(|| case.libtorch_forward());
            let log_std = case.net().log_std().detach().copy().set_requires_grad(true);
            let leaves = heads
                .each_ref()
                .map(|h| h.detach().copy().set_requires_grad(true));
            let want = libtorch_terms(&case, &leaves, &log_std);
            want.backward();
            let head_values = heads.each_ref().map(floats);
            let outputs = HeadOutputs {
                mean: &head_values[0],
                action: &case.input.actions[..depth].concat(),
                value: &head_values[1],
                reward: &head_values[2],
            };
            let (stats, grads) = tree_terms(
                &case.cfg,
                &case.input,
                &outputs,
                &floats(&log_std),
                &case.whole,
                true,
            );
            let want_total = f64::try_from(want.detach()).unwrap();
            assert!(
                (stats.total - want_total).abs() <= 1e-5 * (1.0 + want_total.abs()),
                "{what} total: {} vs {want_total}",
                stats.total
            );
            for (name, got, leaf) in [
                ("mean", &grads.mean, &leaves[0]),
                ("value", &grads.value, &leaves[1]),
                ("reward", &grads.reward, &leaves[2]),
                ("log_std", &grads.log_std, &log_std),
            ] {
                assert_close(got, &floats(&leaf.grad()), 1e-5, &format!("{what} d{name}"));
            }
        }
    }

    #[test]
    fn backward_gives_the_parameter_gradients_of_libtorch_autograd() {
        for (algo, depth, entropy_coef) in TREE_CASES {
            let mut case = TreeCase::new(algo, depth, entropy_coef);
            // Arbitrary gradients on the heads' outputs: the backward pass is linear in them.
            let (_, heads) = case.libtorch_forward();
            let upstream = heads.each_ref().map(|h| h.randn_like().detach());
            let surrogate = heads
                .iter()
                .zip(&upstream)
                .map(|(h, g)| (h * g).sum(Kind::Float))
                .reduce(|a, b| a + b)
                .expect("three heads");
            surrogate.backward();
            let grads = HeadGrads {
                mean: floats(&upstream[0]),
                value: floats(&upstream[1]),
                reward: floats(&upstream[2]),
                log_std: vec![0.0; case.input.act_dim],
            };
            case.adam.zero_grad();
            tch::no_grad(|| {
                let pass = case.layers.forward(&case.input, &case.cfg);
                case.layers.backward(&pass, grads);
            });
            assert_gradients_match(&case.vs, &case.adam, &format!("{algo} d={depth}"));
        }
    }
}
