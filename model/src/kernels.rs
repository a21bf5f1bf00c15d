//! Plain-Rust kernels shared by inference (the policy mean, [`crate::policy_mean`]) and the
//! learner's hand-written backward pass: elementwise work at these layer sizes costs more
//! through libtorch's per-call overhead than the arithmetic itself.

/// `tanh`, vectorised: `tanh(x) = (1 − e)/(1 + e)` with `e = exp(−2|x|)` from a degree-7
/// polynomial after range reduction, and its odd Taylor series near zero where that form
/// cancels. Absolute error below 2e-7; NaN stays NaN. (libtorch's own tanh, through MKL's
/// accurate vector path, costs several times a whole layer's GEMM here.)
#[inline(always)]
fn tanh_scalar(x: f32) -> f32 {
    let a = x.abs();
    let a = if a > 9.0 { 9.0 } else { a };
    // exp(−2a) = 2ⁿ·exp(r), n = round(−2a / ln 2), |r| ≤ ln 2 / 2.
    // Adding 1.5·2²³ rounds to an integer and leaves it in the low mantissa bits, which
    // give 2ⁿ's exponent without a float-to-int conversion (that one would not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let t = -2.0 * a;
    let shifted = t * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = (t - n * 0.693_359_4) + n * 2.121_944_4e-4;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    let exponent = (shifted.to_bits() as i32 - ROUND.to_bits() as i32 + 127) << 23;
    let e = p * f32::from_bits(exponent as u32);
    let far = ((1.0 - e) / (1.0 + e)).copysign(x);
    let x2 = x * x;
    let near = x
        * (1.0
            + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0 + x2 * (62.0 / 2835.0)))));
    if a < 0.3 { near } else { far }
}

#[inline(always)]
fn tanh_each(xs: &mut [f32]) {
    for x in xs {
        *x = tanh_scalar(*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tanh_each_avx2(xs: &mut [f32]) {
    tanh_each(xs)
}

/// `tanh` of every element, in place.
pub fn tanh_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { tanh_each_avx2(xs) };
    }
    tanh_each(xs)
}

/// Scales a row to unit length, the norm clamped at 1e-6 (the abstract state's projection);
/// returns the norm.
pub fn unit_row(row: &mut [f32]) -> f32 {
    let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
    row.iter_mut().for_each(|v| *v /= norm);
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_is_within_2e7_of_the_exact_one() {
        let xs: Vec<f32> = (-200_000..=200_000)
            .map(|i| i as f32 * 1e-4)
            .chain([1e-30, -0.0, 50.0, -1e30])
            .collect();
        let mut got = xs.clone();
        tanh_in_place(&mut got);
        for (x, g) in xs.iter().zip(&got) {
            let want = (*x as f64).tanh();
            assert!(
                (*g as f64 - want).abs() < 2e-7,
                "tanh({x}) = {g}, want {want}"
            );
        }
        let mut nan = [f32::NAN];
        tanh_in_place(&mut nan);
        assert!(nan[0].is_nan());
    }
}
