//! e^x for f32 without a call per value, and the row loops that spend most of their time in
//! it: attention's softmax, Llama's SiLU and the towers' GELUs. libm's `expf` took 3 ns a
//! score of the prefill's softmax here (4 ms a layer), its `erff` a fifth of the vision
//! towers' and projector's time; branch-free polynomials let the loops vectorize (8 lanes
//! under AVX2 + FMA, chosen at run time like the GEMV's axpy).

#[cfg(target_arch = "x86_64")]
use super::cpu::has_avx2_fma;

/// Inputs below this underflow to 0 (e^x < the smallest normal f32); above the upper bound
/// 2^n would leave the exponent's range.
const EXP_LOW: f32 = -87.336_55;
const EXP_HIGH: f32 = 88.0;

/// e^x to about 1 ulp (Cephes' expf: x = n ln2 + r, n rounded to nearest, a degree-5 polynomial
/// for e^r, 2^n built in the exponent bits). -inf gives 0, as a masked score needs; NaN stays
/// NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to an integer held in the low mantissa bits, which
    // (unlike a float-to-int cast, saturating in Rust) vectorizes.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(EXP_LOW, EXP_HIGH);
    let shifted = xc.mul_add(std::f32::consts::LOG2_E, ROUND);
    let n = shifted - ROUND;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, xc));
    let mut p = 1.987_569_1e-4_f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let er = p.mul_add(r * r, r) + 1.0;
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let two_n = f32::from_bits(n_bits.wrapping_add(127) << 23);
    if x < EXP_LOW {
        0.0
    } else {
        er * two_n
    }
}

const LANES: usize = 8;

/// `out = softmax(src * scale + mask)`; max and sum over eight lanes so that they vectorize.
#[inline(always)]
fn softmax_row_body(scale: f32, src: &[f32], mask: Option<&[f32]>, out: &mut [f32]) {
    match mask {
        Some(mask) => {
            for ((o, &s), &m) in out.iter_mut().zip(src).zip(mask) {
                *o = s.mul_add(scale, m);
            }
        }
        None => {
            for (o, &s) in out.iter_mut().zip(src) {
                *o = s * scale;
            }
        }
    }
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = out.chunks_exact(LANES);
    let mut max = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    for chunk in chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l = l.max(v);
        }
    }
    max = lanes.iter().fold(max, |a, &b| a.max(b));
    for v in out.iter_mut() {
        *v = exp(*v - max);
    }
    let mut sums = [0f32; LANES];
    let chunks = out.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    for chunk in chunks {
        for (s, &v) in sums.iter_mut().zip(chunk) {
            *s += v;
        }
    }
    let inv = 1.0 / (sums.iter().sum::<f32>() + tail);
    for v in out.iter_mut() {
        *v *= inv;
    }
}

#[inline(always)]
fn silu_mul_row_body(gate: &[f32], up: &[f32], out: &mut [f32]) {
    for ((o, &g), &u) in out.iter_mut().zip(gate).zip(up) {
        *o = g / (1.0 + exp(-g)) * u;
    }
}

/// erfc(z) for z >= 0 within 2e-5 relative everywhere (9e-8 where z < 4): the Chebyshev
/// fit of Numerical Recipes' `erfcc` (fractional error < 1.2e-7 in exact arithmetic) on our
/// exp. Relative accuracy in the tail is the point: 1 + erf(x) for negative x is erfc(-x).
#[inline(always)]
fn erfc_nonnegative(z: f32) -> f32 {
    const C: [f32; 10] = [
        -1.265_512_2,
        1.000_023_7,
        0.374_091_96,
        0.096_784_18,
        -0.186_288_06,
        0.278_868_07,
        -1.135_204,
        1.488_515_9,
        -0.822_152_24,
        0.170_872_77,
    ];
    let t = 1.0 / 0.5f32.mul_add(z, 1.0);
    let mut p = C[9];
    for &c in C[1..9].iter().rev() {
        p = p.mul_add(t, c);
    }
    t * exp(t.mul_add(p, (-z).mul_add(z, C[0])))
}

/// `gelu(x) = x/2 (1 + erf(x/sqrt 2))` in place: within 1.1e-7 max(1, |x|) of the exact
/// value and 2e-5 of it relative (PyTorch's f32 GELU: 1.6e-7, and no relative bound in the
/// negative tail, where its 1 + erf cancels).
#[inline(always)]
fn gelu_erf_row_body(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        let c = erfc_nonnegative(x.abs() * std::f32::consts::FRAC_1_SQRT_2);
        let one_plus_erf = if *x >= 0.0 { 2.0 - c } else { c };
        *x = 0.5 * *x * one_plus_erf;
    }
}

/// `gelu_tanh(x) = x/2 (1 + tanh(u))`, `u = sqrt(2/pi) (x + 0.044715 x^3)`, in place, as
/// `x / (1 + e^(-2u))` (the same function; no cancellation in the negative tail).
#[inline(always)]
fn gelu_tanh_row_body(xs: &mut [f32]) {
    const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;
    for x in xs.iter_mut() {
        let u = SQRT_TWO_OVER_PI * (0.044_715 * *x * *x).mul_add(*x, *x);
        *x /= 1.0 + exp(-2.0 * u);
    }
}

pub type SoftmaxRow = fn(f32, &[f32], Option<&[f32]>, &mut [f32]);
pub type ActivationRow = fn(&mut [f32]);
pub type SiluMulRow = fn(&[f32], &[f32], &mut [f32]);

/// The softmax row loop for this CPU.
pub fn softmax_row() -> SoftmaxRow {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the features the function is compiled for were detected at run time.
            return |scale, src, mask, out| unsafe { softmax_row_avx2(scale, src, mask, out) };
        }
    }
    softmax_row_body
}

/// The SiLU row loop for this CPU.
pub fn silu_mul_row() -> SiluMulRow {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: as above.
            return |gate, up, out| unsafe { silu_mul_row_avx2(gate, up, out) };
        }
    }
    silu_mul_row_body
}

/// The erf GELU's row loop for this CPU.
pub fn gelu_erf_row() -> ActivationRow {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: as above.
            return |xs| unsafe { gelu_erf_row_avx2(xs) };
        }
    }
    gelu_erf_row_body
}

/// The tanh GELU's row loop for this CPU.
pub fn gelu_tanh_row() -> ActivationRow {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: as above.
            return |xs| unsafe { gelu_tanh_row_avx2(xs) };
        }
    }
    gelu_tanh_row_body
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_row_avx2(scale: f32, src: &[f32], mask: Option<&[f32]>, out: &mut [f32]) {
    softmax_row_body(scale, src, mask, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn silu_mul_row_avx2(gate: &[f32], up: &[f32], out: &mut [f32]) {
    silu_mul_row_body(gate, up, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_erf_row_avx2(xs: &mut [f32]) {
    gelu_erf_row_body(xs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_tanh_row_avx2(xs: &mut [f32]) {
    gelu_tanh_row_body(xs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_two_ulp_of_libm_and_exact_at_the_ends() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (ours, reference) = (exp(x), x.exp());
            worst = worst.max((ours - reference).abs() / reference);
            x += 0.0137;
        }
        // 2 ulp of f32 is 2.4e-7.
        assert!(worst < 2.4e-7, "worst relative error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn the_dispatched_rows_equal_the_portable_ones() {
        let src: Vec<f32> = (0..37)
            .map(|i| ((i * 7919) % 61) as f32 * 0.3 - 9.0)
            .collect();
        let mask: Vec<f32> = (0..37)
            .map(|i| if i > 30 { f32::NEG_INFINITY } else { 0.0 })
            .collect();
        let (mut a, mut b) = (vec![0f32; 37], vec![0f32; 37]);
        softmax_row()(0.5, &src, Some(&mask), &mut a);
        softmax_row_body(0.5, &src, Some(&mask), &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-7, "{x} vs {y}");
        }
        assert!(a[31..].iter().all(|&p| p == 0.0), "masked scores get 0");
        assert!((a.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        silu_mul_row()(&src, &[2.0; 37], &mut a);
        silu_mul_row_body(&src, &[2.0; 37], &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }

    /// Both GELUs against the exact functions in f64 on a grid from -12 to 12, through the
    /// loop this CPU dispatches to.
    #[test]
    fn gelus_are_within_their_bounds_of_the_exact_values() {
        let xs: Vec<f32> = (0..48_001).map(|i| -12.0 + i as f32 * 5e-4).collect();
        let exact_erf = |x: f64| 0.5 * x * candle_core::cpu::erf::erfc_f64(-x / 2f64.sqrt());
        // 1 + tanh(u) = 2 / (1 + e^(-2u)); the tanh form cancels even in f64 in the tail.
        let exact_tanh = |x: f64| {
            let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
            x / (1.0 + (-2.0 * u).exp())
        };
        type Exact<'a> = &'a dyn Fn(f64) -> f64;
        let cases: [(ActivationRow, Exact, f64); 2] = [
            (gelu_erf_row(), &exact_erf, 2e-5),
            (gelu_tanh_row(), &exact_tanh, 1e-5),
        ];
        for (row, exact, relative) in cases {
            let mut ours = xs.clone();
            row(&mut ours);
            for (&x, &y) in xs.iter().zip(&ours) {
                let e = exact(x as f64);
                let err = (y as f64 - e).abs();
                assert!(
                    err <= 1.2e-7 * (x.abs() as f64).max(1.0),
                    "gelu({x}) = {y}, exact {e}"
                );
                // Relative only where the value is a normal f32 (the far tail underflows).
                if e.abs() > 1e-30 {
                    assert!(err <= relative * e.abs(), "gelu({x}) = {y}, exact {e}");
                }
            }
        }
    }
}
