//! Plain-Rust kernels shared by inference (the policy mean, [`crate::policy_mean`], and the
//! implicit model the planner runs, [`crate::implicit`]) and the learner's hand-written
//! backward pass: at these layer sizes, work through libtorch's per-call overhead costs more
//! than the arithmetic itself.

use std::collections::HashMap;
use std::ops::Range;

use anyhow::{Context, Result, ensure};
use tch::Tensor;

/// `tanh`, vectorised: `x·P(x²)/Q(x²)` with `x` clamped to ±9 (where `tanh` rounds to ±1 in
/// `f32`), `P` of degree 6 and `Q` of degree 3: a minimax fit on [0, 9] (`model/tanh_fit.py`;
/// 6e-9 in exact arithmetic). Evaluated in `f32`, absolute error below 4e-7, never past ±1;
/// NaN stays NaN.
/// One division and ten multiply-adds a lane, no exponential: half the operations of
/// `(1 − e)/(1 + e)` with `e = exp(−2|x|)`, which took a third of the planner's time at batch
/// 64. (libtorch's own tanh, through MKL's accurate vector path, costs several times more.)
/// `FMA` fuses the multiply-adds where the CPU has them (elsewhere `mul_add` is a slow call).
#[inline(always)]
fn tanh_scalar<const FMA: bool>(x: f32) -> f32 {
    const P: [f32; 7] = [
        -8.293_544e-14,
        5.193_664e-11,
        -2.003_177_9e-8,
        1.110_241_2e-5,
        3.098_713_2e-3,
        1.307_921_7e-1,
        9.999_999_4e-1,
    ];
    const Q: [f32; 4] = [2.538_685_2e-4, 2.447_399_9e-2, 4.641_253_7e-1, 1.0];
    let step = |acc: f32, t: f32, c: f32| if FMA { acc.mul_add(t, c) } else { acc * t + c };
    let x = x.clamp(-9.0, 9.0);
    let t = x * x;
    let p = P[1..].iter().fold(P[0], |acc, &c| step(acc, t, c));
    let q = Q[1..].iter().fold(Q[0], |acc, &c| step(acc, t, c));
    // Rounding near ±9 can land a step past ±1.
    (x * p / q).clamp(-1.0, 1.0)
}

#[inline(always)]
fn tanh_each<const FMA: bool>(xs: &mut [f32]) {
    for x in xs {
        *x = tanh_scalar::<FMA>(*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
fn tanh_each_avx512(xs: &mut [f32]) {
    tanh_each::<true>(xs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tanh_each_avx2(xs: &mut [f32]) {
    tanh_each::<true>(xs)
}

/// `tanh` of every element, in place.
pub fn tanh_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { tanh_each_avx512(xs) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            return unsafe { tanh_each_avx2(xs) };
        }
    }
    tanh_each::<false>(xs)
}

/// Scales a row to unit length, the norm clamped at 1e-6 (the abstract state's projection);
/// returns the norm. The squares are summed in eight running sums, which the compiler adds
/// side by side in vector registers: a single running sum makes every addition wait for the
/// one before.
pub fn unit_row(row: &mut [f32]) -> f32 {
    let mut sums = [0f32; 8];
    let mut chunks = row.chunks_exact(8);
    for chunk in &mut chunks {
        for (sum, v) in sums.iter_mut().zip(chunk) {
            *sum += v * v;
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|v| v * v).sum();
    let norm = (sums.iter().sum::<f32>() + tail).sqrt().max(1e-6);
    row.iter_mut().for_each(|v| *v /= norm);
    norm
}

/// Writes the transpose of the `rows × cols` matrix in `src` (rows `src_stride` apart) to
/// `dst` (rows `dst_stride` apart): `dst[c·dst_stride + r] = src[r·src_stride + c]`. Where
/// the CPU has AVX2, whole 8 × 8 blocks go through registers, eight loads and eight stores
/// of a row each (element by element, every store of the learner's per-step weight packing
/// landed on a cache line of its own); the edges go element by element.
pub fn transpose(
    src: &[f32],
    (rows, cols, src_stride): (usize, usize, usize),
    dst: &mut [f32],
    dst_stride: usize,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!(
        cols <= src_stride
            && rows <= dst_stride
            && src.len() >= (rows - 1) * src_stride + cols
            && dst.len() >= (cols - 1) * dst_stride + rows,
        "transpose: {rows} × {cols} does not fit the buffers"
    );
    // The rows and columns the blocks covered.
    #[cfg(target_arch = "x86_64")]
    let whole = if std::is_x86_feature_detected!("avx2") {
        let whole = (rows / 8 * 8, cols / 8 * 8);
        for r in (0..whole.0).step_by(8) {
            for c in (0..whole.1).step_by(8) {
                // SAFETY: the CPU has AVX2, and the block's rows and columns lie within the
                // sizes checked above.
                unsafe {
                    transpose_8x8_avx2(
                        src.as_ptr().add(r * src_stride + c),
                        src_stride,
                        dst.as_mut_ptr().add(c * dst_stride + r),
                        dst_stride,
                    )
                }
            }
        }
        whole
    } else {
        (0, 0)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let whole = (0, 0);
    let mut one = |r: usize, c: usize| dst[c * dst_stride + r] = src[r * src_stride + c];
    // The right edge beside the blocks, then every row below them.
    for r in 0..whole.0 {
        for c in whole.1..cols {
            one(r, c);
        }
    }
    for r in whole.0..rows {
        for c in 0..cols {
            one(r, c);
        }
    }
}

/// One 8 × 8 block of [`transpose`]: pairs of rows interleaved, then pairs of pairs, then
/// the 128-bit halves exchanged.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transpose_8x8_avx2(src: *const f32, src_stride: usize, dst: *mut f32, dst_stride: usize) {
    use std::arch::x86_64::*;
    // SAFETY (all the loads and stores): the caller gives 8 rows of 8 values on each side.
    let row = |i: usize| unsafe { _mm256_loadu_ps(src.add(i * src_stride)) };
    let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
    let (r4, r5, r6, r7) = (row(4), row(5), row(6), row(7));
    let unpack = |a, b| (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
    let (t0, t1) = unpack(r0, r1);
    let (t2, t3) = unpack(r2, r3);
    let (t4, t5) = unpack(r4, r5);
    let (t6, t7) = unpack(r6, r7);
    let shuffle = |a, b| {
        (
            _mm256_shuffle_ps::<0x44>(a, b),
            _mm256_shuffle_ps::<0xEE>(a, b),
        )
    };
    let (u0, u1) = shuffle(t0, t2);
    let (u2, u3) = shuffle(t1, t3);
    let (u4, u5) = shuffle(t4, t6);
    let (u6, u7) = shuffle(t5, t7);
    let columns = [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ];
    for (i, column) in columns.into_iter().enumerate() {
        unsafe { _mm256_storeu_ps(dst.add(i * dst_stride), column) };
    }
}

/// Columns in one panel of a packed matrix ([`Panels`]).
pub const PANEL: usize = 32;

/// A `k × n` matrix (a layer's inputs × outputs) packed for [`gemm_accumulate`]: its columns
/// in panels of [`PANEL`] (the last one narrower), each panel's `k` rows of `width` values
/// one after another. The columns a register tile multiplies then lie in one contiguous
/// block (16 KiB at k = 128) that stays in L1 cache while every row of `a` passes over it;
/// read out of a row-major matrix with a stride of `n`, the same columns kept missing the
/// cache (docs/benchmarks.md, "Packed weights", has the measurements).
pub struct Panels {
    data: Vec<f32>,
    k: usize,
    n: usize,
}

impl Panels {
    /// A matrix of no rows and no columns, to be packed into later (a buffer kept across
    /// the learner's steps: [`Panels::repack`], [`Panels::repack_transposed`]).
    pub fn empty() -> Panels {
        Panels {
            data: Vec::new(),
            k: 0,
            n: 0,
        }
    }

    /// Packs the row-major `k × n` matrix `b`.
    pub fn pack(b: &[f32], k: usize, n: usize) -> Panels {
        let mut panels = Panels::empty();
        panels.repack(b, k, n);
        panels
    }

    /// Packs the row-major `k × n` matrix `b` in place of what this held, in its buffer.
    pub fn repack(&mut self, b: &[f32], k: usize, n: usize) {
        assert_eq!(
            b.len(),
            k * n,
            "panels: {} values do not make {k} × {n}",
            b.len()
        );
        self.data.clear();
        for first in (0..n).step_by(PANEL) {
            let columns = first..n.min(first + PANEL);
            for row in b.chunks_exact(n.max(1)) {
                self.data.extend_from_slice(&row[columns.clone()]);
            }
        }
        (self.k, self.n) = (k, n);
    }

    /// Packs the transpose of the row-major `n × k` matrix `t` (a layer's `[outputs][inputs]`
    /// weight, as libtorch keeps it): `t`'s rows become the columns.
    pub fn pack_transposed(t: &[f32], n: usize, k: usize) -> Panels {
        let mut panels = Panels::empty();
        panels.repack_transposed(t, n, k);
        panels
    }

    /// [`Panels::pack_transposed`] in place of what this held, in its buffer (every value
    /// is written, so it is not cleared first).
    pub fn repack_transposed(&mut self, t: &[f32], n: usize, k: usize) {
        assert_eq!(
            t.len(),
            k * n,
            "panels: {} values do not make {n} × {k}",
            t.len()
        );
        self.data.resize(k * n, 0.0);
        (self.k, self.n) = (k, n);
        if k == 0 {
            return;
        }
        // Each panel is the transpose of `width` rows of `t`.
        let panels = self.data.chunks_mut(PANEL * k).zip(t.chunks(PANEL * k));
        for (panel, columns) in panels {
            let width = columns.len() / k;
            transpose(columns, (width, k, k), panel, width);
        }
    }

    /// Every row.
    pub fn all(&self) -> PanelRows<'_> {
        self.rows(0..self.k)
    }

    /// Rows `range` (a layer's inputs `range`), as a `range.len() × n` matrix.
    pub fn rows(&self, range: std::ops::Range<usize>) -> PanelRows<'_> {
        assert!(
            range.start <= range.end && range.end <= self.k,
            "rows out of the matrix"
        );
        PanelRows {
            data: &self.data,
            rows: self.k,
            first: range.start,
            k: range.len(),
            n: self.n,
        }
    }
}

/// Some consecutive rows of [`Panels`]: the `b` of a product.
#[derive(Clone, Copy)]
pub struct PanelRows<'a> {
    data: &'a [f32],
    /// Rows of the whole matrix.
    rows: usize,
    first: usize,
    k: usize,
    n: usize,
}

impl PanelRows<'_> {
    /// Where column `col` of the first selected row lies in the data, and the distance from
    /// one row to the next in that column's panel.
    #[inline(always)]
    fn column(&self, col: usize) -> (usize, usize) {
        let panel = col / PANEL;
        let width = PANEL.min(self.n - panel * PANEL);
        (
            panel * PANEL * self.rows + self.first * width + col % PANEL,
            width,
        )
    }
}

/// `c += a·b` for row-major `a` (`m × k`) and `c` (`m × n`), `m` taken from `c`, and `b`
/// packed ([`Panels`]). Tiles of `c` up to six rows by two vector registers wide stay in
/// registers through the whole `k` loop, each step two loads of `b`, six broadcasts of `a`
/// and twelve fused multiply-adds; written for AVX-512 and for AVX2 (the widest the CPU has
/// runs), and as a plain loop elsewhere. At the layer sizes here (k, n ≤ a few hundred) `b`
/// stays in cache, so `a` is not packed and a call costs little more than its arithmetic (a
/// general GEMM's packing and set-up cost tens of microseconds at one row).
pub fn gemm_accumulate(a: &[f32], b: PanelRows<'_>, c: &mut [f32]) {
    let (k, n) = (b.k, b.n);
    let m = c.len() / n.max(1);
    assert!(
        c.len() == m * n && a.len() == m * k,
        "gemm: a {} values, c {} do not make {m} × {k} by {k} × {n}",
        a.len(),
        c.len()
    );
    // Nothing to add (and with no rows of `b`, no column of it to point at).
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for, and the shapes
            // were checked above.
            return unsafe { avx512::gemm(a, b, c) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            return unsafe { avx2::gemm(a, b, c) };
        }
    }
    gemm_plain(a, b, c)
}

/// The same product as plain loops: CPUs without AVX2, and the tests' second opinion.
fn gemm_plain(a: &[f32], b: PanelRows<'_>, c: &mut [f32]) {
    let (k, n) = (b.k, b.n);
    if k == 0 || n == 0 {
        return;
    }
    for (a_row, c_row) in a.chunks_exact(k).zip(c.chunks_exact_mut(n)) {
        for (col, y) in c_row.iter_mut().enumerate() {
            let (at, stride) = b.column(col);
            for (kk, x) in a_row.iter().enumerate() {
                *y += x * b.data[at + kk * stride];
            }
        }
    }
}

/// One SIMD kernel per instruction set: the vector type, its width, and its load, store,
/// broadcast and fused multiply-add.
#[cfg(target_arch = "x86_64")]
macro_rules! simd_gemm {
    ($isa:ident, $features:literal, $vector:ty, $lanes:literal,
     $load:ident, $store:ident, $splat:ident, $fma:ident) => {
        mod $isa {
            use std::arch::x86_64::*;

            const LANES: usize = $lanes;
            // A vector of columns then never straddles two panels.
            const _: () = assert!(super::PANEL % LANES == 0);

            /// See [`super::gemm_accumulate`]; the caller checked the shapes.
            #[target_feature(enable = $features)]
            pub unsafe fn gemm(a: &[f32], b: super::PanelRows<'_>, c: &mut [f32]) {
                let (k, n) = (b.k, b.n);
                let m = c.len() / n;
                let (a, c) = (a.as_ptr(), c.as_mut_ptr());
                let mut j = 0;
                while j + LANES <= n {
                    // Six rows by two vectors: twelve independent multiply-add chains; one
                    // or two rows take up to four vectors, for the same reason.
                    let vectors = ((n - j) / LANES).min(if m > 2 { 2 } else { 4 });
                    let mut i = 0;
                    while i < m {
                        let rows = (m - i).min(6);
                        // SAFETY: rows i..i + rows and columns j..j + vectors·LANES lie inside
                        // the matrices.
                        unsafe {
                            let (a, c) = (a.add(i * k), c.add(i * n + j));
                            match (rows, vectors) {
                                (6, 2) => tile::<6, 2>(a, columns(b, j), c, k, n),
                                (5, 2) => tile::<5, 2>(a, columns(b, j), c, k, n),
                                (4, 2) => tile::<4, 2>(a, columns(b, j), c, k, n),
                                (3, 2) => tile::<3, 2>(a, columns(b, j), c, k, n),
                                (2, 4) => tile::<2, 4>(a, columns(b, j), c, k, n),
                                (2, 3) => tile::<2, 3>(a, columns(b, j), c, k, n),
                                (2, 2) => tile::<2, 2>(a, columns(b, j), c, k, n),
                                (1, 4) => tile::<1, 4>(a, columns(b, j), c, k, n),
                                (1, 3) => tile::<1, 3>(a, columns(b, j), c, k, n),
                                (1, 2) => tile::<1, 2>(a, columns(b, j), c, k, n),
                                (6, _) => tile::<6, 1>(a, columns(b, j), c, k, n),
                                (5, _) => tile::<5, 1>(a, columns(b, j), c, k, n),
                                (4, _) => tile::<4, 1>(a, columns(b, j), c, k, n),
                                (3, _) => tile::<3, 1>(a, columns(b, j), c, k, n),
                                (2, _) => tile::<2, 1>(a, columns(b, j), c, k, n),
                                _ => tile::<1, 1>(a, columns(b, j), c, k, n),
                            }
                        }
                        i += rows;
                    }
                    j += vectors * LANES;
                }
                // The last columns, fewer than a vector (a head's one value, an action).
                if j < n {
                    // SAFETY: the columns j..n lie inside the matrices.
                    unsafe { narrow(a, b, c, m, j) };
                }
            }

            /// `c[.., j..n] += a·b[.., j..n]` for fewer than `LANES` columns: each output is a
            /// dot product along `k`, in four chains of vectors, against its column of `b`
            /// copied out contiguous (a scalar sum along `k` waits on every multiply-add).
            #[target_feature(enable = $features)]
            unsafe fn narrow(
                a: *const f32,
                b: super::PanelRows<'_>,
                c: *mut f32,
                m: usize,
                j: usize,
            ) {
                let (k, n) = (b.k, b.n);
                // On the stack at the layer sizes here; a wider input takes the heap.
                let (mut stack, mut heap) = ([0f32; 512], Vec::new());
                let column: &mut [f32] = if k <= stack.len() {
                    &mut stack[..k]
                } else {
                    heap.resize(k, 0.0);
                    &mut heap
                };
                for col in j..n {
                    let (at, stride) = b.column(col);
                    for (kk, v) in column.iter_mut().enumerate() {
                        *v = b.data[at + kk * stride];
                    }
                    for row in 0..m {
                        // SAFETY: row < m; the vector loads stay below k.
                        unsafe {
                            let (x, w) = (a.add(row * k), column.as_ptr());
                            let mut acc = [$splat(0.0); 4];
                            let mut kk = 0;
                            while kk + 4 * LANES <= k {
                                for (chain, acc) in acc.iter_mut().enumerate() {
                                    let at = kk + chain * LANES;
                                    *acc = $fma($load(x.add(at)), $load(w.add(at)), *acc);
                                }
                                kk += 4 * LANES;
                            }
                            while kk + LANES <= k {
                                acc[0] = $fma($load(x.add(kk)), $load(w.add(kk)), acc[0]);
                                kk += LANES;
                            }
                            // The chains into one vector, its lanes summed pairwise: each
                            // step waits on one addition, not on every lane before it.
                            let one = $splat(1.0);
                            let pairs = [$fma(acc[1], one, acc[0]), $fma(acc[3], one, acc[2])];
                            let mut lanes = [0f32; LANES];
                            $store(lanes.as_mut_ptr(), $fma(pairs[1], one, pairs[0]));
                            let mut width = LANES;
                            while width > 1 {
                                width /= 2;
                                for lane in 0..width {
                                    lanes[lane] += lanes[lane + width];
                                }
                            }
                            let mut sum = lanes[0];
                            for kk in kk..k {
                                sum += *x.add(kk) * column[kk];
                            }
                            *c.add(row * n + col) += sum;
                        }
                    }
                }
            }

            /// The first row and the stride of each of `V` vectors of columns from `j` on.
            #[inline(always)]
            fn columns<const V: usize>(
                b: super::PanelRows<'_>,
                j: usize,
            ) -> [(*const f32, usize); V] {
                let mut columns = [(std::ptr::null(), 0); V];
                for (v, column) in columns.iter_mut().enumerate() {
                    let (at, stride) = b.column(j + v * LANES);
                    *column = (b.data[at..].as_ptr(), stride);
                }
                columns
            }

            /// `c[..R, ..V·LANES] += a[..R, ..k]·b[..k, ..V·LANES]` (leading dimensions `k`
            /// and `n`), the tile held in registers; `b` gives each vector of columns its
            /// first row and its stride.
            #[target_feature(enable = $features)]
            #[inline]
            unsafe fn tile<const R: usize, const V: usize>(
                a: *const f32,
                b: [(*const f32, usize); V],
                c: *mut f32,
                k: usize,
                n: usize,
            ) {
                // SAFETY: the caller keeps the tile inside the matrices.
                unsafe {
                    let mut acc: [[$vector; V]; R] = [[$splat(0.0); V]; R];
                    for r in 0..R {
                        for v in 0..V {
                            acc[r][v] = $load(c.add(r * n + v * LANES));
                        }
                    }
                    for kk in 0..k {
                        let mut w: [$vector; V] = [$splat(0.0); V];
                        for v in 0..V {
                            w[v] = $load(b[v].0.add(kk * b[v].1));
                        }
                        for r in 0..R {
                            let x = $splat(*a.add(r * k + kk));
                            for v in 0..V {
                                acc[r][v] = $fma(x, w[v], acc[r][v]);
                            }
                        }
                    }
                    for r in 0..R {
                        for v in 0..V {
                            $store(c.add(r * n + v * LANES), acc[r][v]);
                        }
                    }
                }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
simd_gemm!(
    avx512,
    "avx512f,fma",
    __m512,
    16,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_set1_ps,
    _mm512_fmadd_ps
);
#[cfg(target_arch = "x86_64")]
simd_gemm!(
    avx2,
    "avx2,fma",
    __m256,
    8,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_set1_ps,
    _mm256_fmadd_ps
);

/// A linear layer `y = x·Wᵀ + b` over row-major activations, the weight kept input-major
/// (`[inputs][outputs]`, libtorch's transposed) and packed for [`gemm_accumulate`]; any
/// range of its inputs can be multiplied alone, so that a layer fed `[s | a]` multiplies `s`
/// and `a` separately.
pub struct Dense {
    /// `[inputs][outputs]`.
    weight: Panels,
    bias: Vec<f32>,
}

impl Dense {
    /// The layer `name` (`name.weight`, `name.bias`) of a network's variables.
    pub fn from_vars(vars: &HashMap<String, Tensor>, name: &str) -> Result<Dense> {
        let get = |part: &str| {
            vars.get(&format!("{name}.{part}"))
                .with_context(|| format!("no {name}.{part} in the network"))
        };
        let (weight, bias) = (get("weight")?, get("bias")?);
        let size = weight.size();
        ensure!(
            size.len() == 2 && bias.size() == [size[0]],
            "{name}: weight {size:?} and bias {:?} do not make a linear layer",
            bias.size()
        );
        let (outputs, inputs) = (size[0] as usize, size[1] as usize);
        let output_major: Vec<f32> = Vec::try_from(weight.detach().contiguous().view([-1]))?;
        Ok(Dense {
            weight: Panels::pack_transposed(&output_major, outputs, inputs),
            bias: Vec::try_from(bias.detach().contiguous().view([-1]))?,
        })
    }

    pub fn inputs(&self) -> usize {
        self.weight.k
    }

    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// `y = x·Wᵀ + b` for `rows` rows of `x`; `y` is resized to `rows × outputs`.
    pub fn forward(&self, x: &[f32], rows: usize, y: &mut Vec<f32>) {
        self.bias_rows(rows, y);
        self.accumulate(x, 0..self.inputs(), y);
    }

    /// Sets `y` to `rows` copies of the bias.
    pub fn bias_rows(&self, rows: usize, y: &mut Vec<f32>) {
        y.clear();
        for _ in 0..rows {
            y.extend_from_slice(&self.bias);
        }
    }

    /// `y += x·W[:, inputs]ᵀ`: `x` holds `inputs.len()` values a row, `y` as many rows of
    /// `outputs`.
    pub fn accumulate(&self, x: &[f32], inputs: Range<usize>, y: &mut [f32]) {
        assert!(inputs.end <= self.inputs(), "inputs out of the layer");
        gemm_accumulate(x, self.weight.rows(inputs), y);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_row_scales_every_length_to_unit_norm_and_clamps_zero() {
        for len in (0..=20).chain([96, 127, 128]) {
            let row: Vec<f32> = (0..len).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
            let want = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
            let mut scaled = row.clone();
            let norm = unit_row(&mut scaled);
            if want < 1e-6 {
                assert_eq!(norm, 1e-6, "length {len}: the clamp");
                continue;
            }
            assert!(
                (norm as f64 - want).abs() <= 1e-6 * want,
                "length {len}: norm {norm} vs {want}"
            );
            for (s, v) in scaled.iter().zip(&row) {
                assert_eq!(*s, v / norm, "length {len}: each value divided by the norm");
            }
        }
        let mut zeros = [0f32; 96];
        assert_eq!(unit_row(&mut zeros), 1e-6);
        assert!(zeros.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn tanh_is_within_4e7_of_the_exact_one() {
        let xs: Vec<f32> = (-200_000..=200_000)
            .map(|i| i as f32 * 1e-4)
            .chain([1e-30, -0.0, 50.0, -1e30, f32::INFINITY, f32::NEG_INFINITY])
            .collect();
        let mut got = xs.clone();
        tanh_in_place(&mut got);
        let plain: Vec<f32> = xs.iter().map(|&x| tanh_scalar::<false>(x)).collect();
        for (x, g) in [&got, &plain].into_iter().flat_map(|g| xs.iter().zip(g)) {
            let want = (*x as f64).tanh();
            assert!(
                (*g as f64 - want).abs() < 4e-7 && g.abs() <= 1.0,
                "tanh({x}) = {g}, want {want}"
            );
        }
        let mut nan = [f32::NAN];
        tanh_in_place(&mut nan);
        assert!(nan[0].is_nan());
    }

    /// `c + a·b` in f64, the plain triple loop.
    fn reference(a: &[f32], b: &[f32], c: &[f32], k: usize, n: usize) -> Vec<f64> {
        let m = c.len() / n;
        let mut out: Vec<f64> = c.iter().map(|&v| v as f64).collect();
        for i in 0..m {
            for kk in 0..k {
                for j in 0..n {
                    out[i * n + j] += a[i * k + kk] as f64 * b[kk * n + j] as f64;
                }
            }
        }
        out
    }

    #[test]
    fn gemm_matches_the_triple_loop_at_every_tile_edge() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // Rows and columns around each tile size, the layer shapes, k = 1, and an input
        // wider than the narrow columns' stack copy.
        for (m, k, n) in [
            (1, 128, 128),
            (25, 131, 128),
            (64, 11, 128),
            (9, 128, 3),
            (17, 64, 1),
            (3, 1, 25),
            (8, 7, 16),
            (13, 33, 40),
            (4, 600, 2),
            // Three and four vectors of one or two rows across two panels, a last panel
            // holding a whole vector, and no rows or no inner dimension.
            (2, 16, 50),
            (1, 9, 56),
            (2, 5, 48),
            (7, 20, 112),
            (0, 8, 40),
            (3, 0, 40),
        ] {
            let mut values = |len: usize| -> Vec<f32> {
                (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
            };
            let (a, b, c0) = (values(m * k), values(k * n), values(m * n));
            let packed = Panels::pack(&b, k, n);
            let mut c = c0.clone();
            gemm_accumulate(&a, packed.all(), &mut c);
            let mut plain = c0.clone();
            gemm_plain(&a, packed.all(), &mut plain);
            // Every kernel this CPU can run, not only the widest that `gemm_accumulate` picks.
            #[cfg(target_arch = "x86_64")]
            let narrower = if k > 0
                && std::is_x86_feature_detected!("avx2")
                && std::is_x86_feature_detected!("fma")
            {
                let mut c = c0.clone();
                // SAFETY: the CPU has the features; the shapes hold (k > 0, as the caller
                // checks).
                unsafe { avx2::gemm(&a, packed.all(), &mut c) };
                c
            } else {
                plain.clone()
            };
            #[cfg(not(target_arch = "x86_64"))]
            let narrower = plain.clone();
            for (got, want) in [&c, &plain, &narrower].into_iter().flat_map(|got| {
                got.iter()
                    .zip(reference(&a, &b, &c0, k, n))
                    .collect::<Vec<_>>()
            }) {
                assert!(
                    (*got as f64 - want).abs() < 1e-5 * (1.0 + k as f64).sqrt(),
                    "{m}×{k}·{k}×{n}: {got} vs {want}"
                );
            }
        }
    }

    /// A layer fed `[s | a]` multiplies each part by its own rows of the packed weight.
    #[test]
    fn gemm_over_some_rows_of_a_packed_matrix() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        for (m, rows, range, n) in [
            (7, 131, 128..131, 128),
            (25, 131, 0..128, 70),
            (2, 40, 5..37, 3),
            (5, 40, 5..37, 40),
            (1, 40, 3..29, 56),
            (4, 40, 40..40, 40),
        ] {
            let mut values = |len: usize| -> Vec<f32> {
                (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
            };
            let k = range.len();
            let (a, b, c0) = (values(m * k), values(rows * n), values(m * n));
            let mut c = c0.clone();
            gemm_accumulate(&a, Panels::pack(&b, rows, n).rows(range.clone()), &mut c);
            let part = &b[range.start * n..range.end * n];
            for (got, want) in c.iter().zip(reference(&a, part, &c0, k, n)) {
                assert!(
                    (*got as f64 - want).abs() < 1e-5 * (1.0 + k as f64).sqrt(),
                    "{m}×{k}·{k}×{n} of rows {range:?}: {got} vs {want}"
                );
            }
        }
    }

    /// Every value lands where a transpose puts it, in whole blocks and at the edges, with
    /// strides wider than the rows; what lies between the rows is left alone.
    #[test]
    fn a_transpose_moves_every_value_and_nothing_else() {
        for (rows, cols) in [(8, 8), (16, 24), (17, 9), (3, 30), (31, 1), (1, 1), (0, 3)] {
            let (src_stride, dst_stride) = (cols + 5, rows + 3);
            let src: Vec<f32> = (0..rows * src_stride).map(|i| i as f32).collect();
            let mut dst = vec![-1.0; cols * dst_stride];
            transpose(&src, (rows, cols, src_stride), &mut dst, dst_stride);
            for c in 0..cols {
                for r in 0..dst_stride {
                    let want = if r < rows {
                        src[r * src_stride + c]
                    } else {
                        -1.0
                    };
                    assert_eq!(dst[c * dst_stride + r], want, "{rows} × {cols} at {r}, {c}");
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "does not fit")]
    fn a_transpose_refuses_buffers_too_small() {
        transpose(&[0.0; 15], (4, 4, 4), &mut [0.0; 16], 4);
    }

    /// A layer's `[outputs][inputs]` weight packs as its transpose would, every panel width.
    #[test]
    fn packing_a_transpose_is_packing_the_transposed_matrix() {
        for (n, k) in [
            (128, 128),
            (70, 131),
            (3, 128),
            (1, 11),
            (33, 5),
            (0, 4),
            (4, 0),
        ] {
            let t: Vec<f32> = (0..n * k).map(|i| i as f32).collect();
            let transposed: Vec<f32> = (0..k * n).map(|i| t[(i % n) * k + i / n]).collect();
            let (got, want) = (
                Panels::pack_transposed(&t, n, k),
                Panels::pack(&transposed, k, n),
            );
            assert_eq!((got.k, got.n), (want.k, want.n), "{n} × {k}");
            assert_eq!(got.data, want.data, "{n} × {k}");
            // Packed again into buffers that held another matrix, of another size.
            let (mut again, mut plain) = (Panels::pack(&[7.0; 35], 5, 7), Panels::empty());
            again.repack_transposed(&t, n, k);
            plain.repack(&transposed, k, n);
            plain.repack(&transposed, k, n);
            assert_eq!(
                (again.k, again.n, &again.data),
                (k, n, &want.data),
                "{n} × {k}"
            );
            assert_eq!(
                (plain.k, plain.n, &plain.data),
                (k, n, &want.data),
                "{n} × {k}"
            );
        }
    }

    #[test]
    #[should_panic(expected = "do not make")]
    fn gemm_refuses_mismatched_shapes() {
        gemm_accumulate(
            &[1.0; 6],
            Panels::pack(&[1.0; 6], 3, 2).all(),
            &mut [0.0; 5],
        );
    }
}
