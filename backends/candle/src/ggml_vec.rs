//! ggml's f32 vector functions as llama.cpp's CPU backend computes them when built for AVX2 and FMA (the
//! build the llama.cpp backend and the tests link), ported operation for operation so that every value
//! comes out bit for bit the same. `ggml_attention.rs` and `ggml_ops.rs` build candle operations on them.
//!
//! - [`soft_max_row`]: `ggml_vec_soft_max_f32` after `ggml_soft_max_ext`'s scale and mask: `x · scale +
//!   mask`, the maximum, then `e^(x − max)` eight values at a time with `ggml_v_expf` (a polynomial with
//!   FMAs, Arm's optimized routine) and a scalar tail with the C library's `expf`; each group of eight is
//!   summed in f32 (`(l₀ + l₄) + (l₂ + l₆)` plus `(l₁ + l₅) + (l₃ + l₇)`) and added to an f64 total; the
//!   values are then multiplied by `f32(1 / total)`.
//! - [`swiglu_row`]: `ggml_vec_swiglu_f32`: `silu(g) · u` with `ggml_v_silu` (`g / (1 + e^−g)`, the same
//!   exponential) eight at a time, `g / (1 + expf(−g)) · u` for the tail.
//! - [`dot`]: `ggml_vec_dot_f32`: four accumulators of eight lanes over steps of 32 values with FMAs,
//!   reduced as `((a₀ + a₂) + (a₁ + a₃))` lane by lane, then lanes `(l₀ + l₄) + (l₁ + l₅)` plus
//!   `(l₂ + l₆) + (l₃ + l₇)` (`hadd`), the rest added one by one as the compiled C loop adds them
//!   ([`rest_split`]).
//! - [`weighted_sum_tiled`] and [`weighted_sum_dot`]: `Σⱼ wⱼ · rowⱼ` for every column of a set of rows,
//!   each column summed as llamafile's tinyBLAS (one accumulator of eight lanes over the whole length,
//!   summed as the softmax groups are) or as [`dot`] sums it: the two ways ggml's `mul_mat` multiplies the
//!   attention weights with the transposed values.
//!
//! Without AVX2 and FMA (checked at run time), each function computes what ggml's plain C build computes
//! instead: `expf`, sums in f64 of f32 products; those agree with the vector code within a few ulps, not
//! bit for bit.

use crate::kernels::simd_available;

/// f32 lanes of an AVX register.
const LANES: usize = 8;
/// Values one step of [`dot`] takes: four accumulators of [`LANES`] (ggml's `GGML_F32_STEP`).
const DOT_STEP: usize = 32;

/// `out = softmax(x · scale + mask)` over one row, as ggml's `soft_max_ext` computes a row of `padded`
/// values of which `x` are the first and the rest are masked out (llama.cpp's attention rows span the
/// KV cache's cells in use rounded up; the masked cells count only through where the vectorised part
/// ends). `padded` below `x.len()` counts as `x.len()`.
pub(crate) fn soft_max_row(
    x: &[f32],
    scale: f32,
    mask: Option<&[f32]>,
    padded: usize,
    out: &mut [f32],
) {
    soft_max_row_with(simd_available(), x, scale, mask, padded, out);
}

fn soft_max_row_with(
    simd: bool,
    x: &[f32],
    scale: f32,
    mask: Option<&[f32]>,
    padded: usize,
    out: &mut [f32],
) {
    let n = x.len();
    assert!(out.len() == n && mask.is_none_or(|m| m.len() == n));
    // `ggml_vec_scale_f32`, then `wp[i] += slope · mask[i]` with slope 1 (an exact FMA).
    match mask {
        Some(mask) => {
            for ((o, &v), &m) in out.iter_mut().zip(x).zip(mask) {
                *o = v * scale + m;
            }
        }
        None => {
            for (o, &v) in out.iter_mut().zip(x) {
                *o = v * scale;
            }
        }
    }
    let max = out
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| if m > v { m } else { v });
    // Where ggml's groups of eight end on the padded row: values before it are in groups.
    let grouped = if simd {
        padded.max(n) / LANES * LANES
    } else {
        0
    };
    let mut sum = 0f64;
    let mut i = 0;
    #[cfg(target_arch = "x86_64")]
    if simd && simd_available() {
        while i < n.min(grouped) {
            let mut group = [f32::NEG_INFINITY; LANES];
            let len = (n - i).min(LANES);
            group[..len].copy_from_slice(&out[i..i + len]);
            // SAFETY: `simd` is only true where AVX2 and FMA were detected.
            let (values, total) = unsafe { avx2::exp_minus(group, max) };
            out[i..i + len].copy_from_slice(&values[..len]);
            sum += f64::from(total);
            i += LANES;
        }
    }
    for v in &mut out[i.min(n)..] {
        *v = (*v - max).exp();
        sum += f64::from(*v);
    }
    let inverse = (1.0 / sum) as f32;
    for v in out.iter_mut() {
        *v *= inverse;
    }
}

/// `out[i] = silu(gate[i]) · up[i]` over one row, as ggml's `swiglu` computes a row.
pub(crate) fn swiglu_row(gate: &[f32], up: &[f32], out: &mut [f32]) {
    swiglu_row_with(simd_available(), gate, up, out);
}

fn swiglu_row_with(simd: bool, gate: &[f32], up: &[f32], out: &mut [f32]) {
    assert!(gate.len() == out.len() && up.len() == out.len());
    let mut i = 0;
    #[cfg(target_arch = "x86_64")]
    if simd && simd_available() {
        while i + LANES <= out.len() {
            // SAFETY: AVX2 and FMA were detected; eight values at `i` in each slice.
            unsafe {
                avx2::swiglu8(
                    &gate[i..i + LANES],
                    &up[i..i + LANES],
                    &mut out[i..i + LANES],
                )
            };
            i += LANES;
        }
    }
    for ((o, &g), &u) in out[i..].iter_mut().zip(&gate[i..]).zip(&up[i..]) {
        *o = g / (1.0 + (-g).exp()) * u;
    }
}

/// `Σ x[i] · y[i]` as ggml's `ggml_vec_dot_f32` sums it.
pub(crate) fn dot(x: &[f32], y: &[f32]) -> f32 {
    dot_with(simd_available(), x, y)
}

fn dot_with(simd: bool, x: &[f32], y: &[f32]) -> f32 {
    assert_eq!(x.len(), y.len());
    #[cfg(target_arch = "x86_64")]
    if simd && simd_available() {
        // SAFETY: AVX2 and FMA were detected; the slices have the same length.
        return unsafe { avx2::dot(x, y) };
    }
    let mut sum = 0f64;
    for (&a, &b) in x.iter().zip(y) {
        sum += f64::from(a * b);
    }
    sum as f32
}

/// `out[d] = Σⱼ weights[j] · row(j)[d]` with each column summed as llamafile's tinyBLAS sums one output
/// of an f32 product (`ggml_mul_mat` with a batch of at least two columns): lane `j mod 8` of one
/// accumulator takes `fma(row(j)[d], weights[j], lane)`, then the lanes are summed.
pub(crate) fn weighted_sum_tiled<'a>(
    weights: &[f32],
    row: impl Fn(usize) -> &'a [f32],
    out: &mut [f32],
) {
    weighted_sum(simd_available(), Order::Tiled, weights, row, out);
}

/// The same with each column summed as [`dot`] sums a product of `padded` values of which `weights` are
/// the first and the rest are zero (`ggml_mul_mat` for one column, over the KV cache's cells).
pub(crate) fn weighted_sum_dot<'a>(
    weights: &[f32],
    row: impl Fn(usize) -> &'a [f32],
    padded: usize,
    out: &mut [f32],
) {
    weighted_sum(simd_available(), Order::Dot { padded }, weights, row, out);
}

/// How ggml orders the terms of one output of an f32 product.
#[derive(Clone, Copy, Debug)]
enum Order {
    /// llamafile's tinyBLAS: one accumulator of [`LANES`].
    Tiled,
    /// `ggml_vec_dot_f32` over `padded` values.
    Dot { padded: usize },
}

fn weighted_sum<'a>(
    simd: bool,
    order: Order,
    weights: &[f32],
    row: impl Fn(usize) -> &'a [f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if simd && simd_available() {
        match order {
            // SAFETY: AVX2 and FMA were detected.
            Order::Tiled => unsafe { avx2::weighted_sum::<1>(weights, &row, weights.len(), out) },
            Order::Dot { padded } => {
                // The terms ggml's four accumulators take; the rest follow one by one.
                let n = padded.max(weights.len());
                let grouped = n / DOT_STEP * DOT_STEP;
                let split = rest_split(grouped, n);
                // SAFETY: AVX2 and FMA were detected.
                unsafe { avx2::weighted_sum::<4>(weights, &row, grouped.min(weights.len()), out) };
                for (j, &w) in weights.iter().enumerate().skip(grouped) {
                    for (o, &v) in out.iter_mut().zip(row(j)) {
                        *o = if j < split {
                            *o + v * w
                        } else {
                            v.mul_add(w, *o)
                        };
                    }
                }
            }
        }
        return;
    }
    let _ = order;
    let mut sums = vec![0f64; out.len()];
    for (j, &w) in weights.iter().enumerate() {
        for (s, &v) in sums.iter_mut().zip(row(j)) {
            *s += f64::from(v * w);
        }
    }
    for (o, s) in out.iter_mut().zip(sums) {
        *o = s as f32;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{DOT_STEP, LANES};
    use crate::kernels::avx2::hsum;

    /// `ggml_v_expf`'s constants (AVX2 version), as the bits of the C source's hexadecimal literals.
    mod expf {
        /// `0x1.8p23`: adding it rounds to an integer.
        pub(super) const ROUND: u32 = 0x4B40_0000;
        /// `0x1.715476p+0`: log2(e).
        pub(super) const LOG2_E: u32 = 0x3FB8_AA3B;
        /// `0x1.62e4p-1`: the high part of ln(2).
        pub(super) const LN2_HI: u32 = 0x3F31_7200;
        /// `0x1.7f7d1cp-20`: the low part of ln(2).
        pub(super) const LN2_LO: u32 = 0x35BF_BE8E;
        /// The polynomial's coefficients, highest degree first: `0x1.0e4020p-7`, `0x1.573e2ep-5`,
        /// `0x1.555e66p-3`, `0x1.fffdb6p-2`, `0x1.ffffecp-1`.
        pub(super) const P: [u32; 5] = [
            0x3C07_2010,
            0x3D2B_9F17,
            0x3E2A_AF33,
            0x3EFF_FEDB,
            0x3F7F_FFF6,
        ];
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn splat(bits: u32) -> __m256 {
        _mm256_set1_ps(f32::from_bits(bits))
    }

    /// e^x on eight lanes, `ggml_v_expf` (AVX2 + FMA) operation for operation.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp8(x: __m256) -> __m256 {
        let r = splat(expf::ROUND);
        let z = _mm256_fmadd_ps(x, splat(expf::LOG2_E), r);
        let n = _mm256_sub_ps(z, r);
        let b = _mm256_fnmadd_ps(
            n,
            splat(expf::LN2_LO),
            _mm256_fnmadd_ps(n, splat(expf::LN2_HI), x),
        );
        let e = _mm256_slli_epi32::<23>(_mm256_castps_si256(z));
        let k = _mm256_castsi256_ps(_mm256_add_epi32(
            e,
            _mm256_castps_si256(_mm256_set1_ps(1.0)),
        ));
        let magnitude = _mm256_andnot_ps(_mm256_set1_ps(-0.0), n);
        let c = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(
            magnitude,
            _mm256_set1_ps(126.0),
        ));
        let u = _mm256_mul_ps(b, b);
        let [p0, p1, p2, p3, p4] = expf::P.map(|bits| splat(bits));
        let j = _mm256_fmadd_ps(
            _mm256_fmadd_ps(_mm256_fmadd_ps(p0, b, p1), u, _mm256_fmadd_ps(p2, b, p3)),
            u,
            _mm256_mul_ps(p4, b),
        );
        if _mm256_movemask_ps(_mm256_castsi256_ps(c)) == 0 {
            return _mm256_fmadd_ps(j, k, k);
        }
        let g = _mm256_and_si256(
            _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LE_OQ>(n, _mm256_setzero_ps())),
            _mm256_set1_epi32(0x8200_0000_u32 as i32),
        );
        let s1 = _mm256_castsi256_ps(_mm256_add_epi32(g, _mm256_set1_epi32(0x7F00_0000)));
        let s2 = _mm256_castsi256_ps(_mm256_sub_epi32(e, g));
        let d = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(
            magnitude,
            _mm256_set1_ps(192.0),
        ));
        let (c, d) = (_mm256_castsi256_ps(c), _mm256_castsi256_ps(d));
        _mm256_or_ps(
            _mm256_and_ps(d, _mm256_mul_ps(s1, s1)),
            _mm256_andnot_ps(
                d,
                _mm256_or_ps(
                    _mm256_and_ps(c, _mm256_mul_ps(_mm256_fmadd_ps(s2, j, s2), s1)),
                    _mm256_andnot_ps(c, _mm256_fmadd_ps(k, j, k)),
                ),
            ),
        )
    }

    /// `e^(x − max)` of eight values and their sum in f32, as one step of `ggml_vec_soft_max_f32`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn exp_minus(x: [f32; LANES], max: f32) -> ([f32; LANES], f32) {
        // SAFETY: reads eight f32 values from an array of eight.
        let x = unsafe { _mm256_loadu_ps(x.as_ptr()) };
        let values = exp8(_mm256_sub_ps(x, _mm256_set1_ps(max)));
        let mut out = [0f32; LANES];
        // SAFETY: writes eight f32 values into an array of eight.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), values) };
        // SAFETY: the features `hsum` needs (AVX2) are enabled here.
        (out, unsafe { hsum(values) })
    }

    /// Eight values of `ggml_vec_swiglu_f32`: `ggml_v_silu(gate) · up`.
    ///
    /// # Safety
    /// Each slice holds at least eight values.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn swiglu8(gate: &[f32], up: &[f32], out: &mut [f32]) {
        debug_assert!(gate.len() >= LANES && up.len() >= LANES && out.len() >= LANES);
        // SAFETY: the caller passes eight values in each slice.
        unsafe {
            let x = _mm256_loadu_ps(gate.as_ptr());
            let exp_neg = exp8(_mm256_sub_ps(_mm256_setzero_ps(), x));
            let silu = _mm256_div_ps(x, _mm256_add_ps(_mm256_set1_ps(1.0), exp_neg));
            _mm256_storeu_ps(
                out.as_mut_ptr(),
                _mm256_mul_ps(silu, _mm256_loadu_ps(up.as_ptr())),
            );
        }
    }

    /// `ggml_vec_dot_f32`'s sum of four accumulators (`GGML_F32x8_REDUCE`): accumulators 0 + 2 and
    /// 1 + 3, their sum, then the lanes with two horizontal additions.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn reduce4(acc: [__m256; 4]) -> f32 {
        let x = _mm256_add_ps(_mm256_add_ps(acc[0], acc[2]), _mm256_add_ps(acc[1], acc[3]));
        let t0 = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
        let t1 = _mm_hadd_ps(t0, t0);
        _mm_cvtss_f32(_mm_hadd_ps(t1, t1))
    }

    /// `ggml_vec_dot_f32`.
    ///
    /// # Safety
    /// `x` and `y` have the same length.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot(x: &[f32], y: &[f32]) -> f32 {
        let n = x.len();
        let grouped = n / DOT_STEP * DOT_STEP;
        let mut acc = [_mm256_setzero_ps(); 4];
        let (px, py) = (x.as_ptr(), y.as_ptr());
        let mut i = 0;
        while i < grouped {
            for (j, a) in acc.iter_mut().enumerate() {
                // SAFETY: `i + 8j + 8 <= grouped <= n` values in each slice.
                unsafe {
                    let at = i + j * LANES;
                    *a = _mm256_fmadd_ps(
                        _mm256_loadu_ps(px.add(at)),
                        _mm256_loadu_ps(py.add(at)),
                        *a,
                    );
                }
            }
            i += DOT_STEP;
        }
        let mut sum = reduce4(acc);
        let split = super::rest_split(grouped, n);
        for (k, (&a, &b)) in x.iter().zip(y).enumerate().skip(grouped) {
            sum = if k < split {
                sum + a * b
            } else {
                a.mul_add(b, sum)
            };
        }
        sum
    }

    /// `out[d] = Σ_{j < terms} weights[j] · row(j)[d]` summed per column as ggml sums one output over
    /// `ACC` accumulators of eight lanes (1: tinyBLAS; 4: `ggml_vec_dot_f32`): term `j` goes to lane
    /// `j mod 8` of accumulator `(j / 8) mod ACC`. Columns are vectorised eight at a time, so each of
    /// ggml's lanes is a vector over the columns here; each lane's FMAs are those ggml makes, and the
    /// lanes are then added in ggml's order ([`super::reduce_slots`]).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn weighted_sum<'a, const ACC: usize>(
        weights: &[f32],
        row: &impl Fn(usize) -> &'a [f32],
        terms: usize,
        out: &mut [f32],
    ) {
        let width = out.len();
        let vectors = width / LANES;
        let slots = ACC * LANES;
        // slot s (lane s mod 8 of accumulator s / 8) of column d at `acc[s * width + d]`.
        let mut acc = vec![0f32; slots * width];
        for (j, &w) in weights[..terms].iter().enumerate() {
            let values = &row(j)[..width];
            let partial = &mut acc[(j % slots) * width..(j % slots + 1) * width];
            let wv = _mm256_set1_ps(w);
            for c in 0..vectors {
                // SAFETY: columns `8c..8c + 8` are within `width` in both slices.
                unsafe {
                    let p = partial.as_mut_ptr().add(c * LANES);
                    let v = _mm256_loadu_ps(values.as_ptr().add(c * LANES));
                    _mm256_storeu_ps(p, _mm256_fmadd_ps(v, wv, _mm256_loadu_ps(p)));
                }
            }
            for (p, &v) in partial[vectors * LANES..]
                .iter_mut()
                .zip(&values[vectors * LANES..])
            {
                *p = v.mul_add(w, *p);
            }
        }
        super::reduce_slots::<ACC>(&acc, out);
    }
}

/// Where the rest of `ggml_vec_dot_f32` (the terms `grouped..n` after its groups of 32) changes
/// arithmetic: the C loop `sum += x[i] * y[i]` is vectorised by the compiler of llama.cpp's build (GCC,
/// `-O3`) into rounded products of eight and then four terms added to the sum in order, and FMAs for the
/// last `(n − grouped) mod 4` terms (read from the linked library's machine code; the tests check it).
fn rest_split(grouped: usize, n: usize) -> usize {
    grouped + (n - grouped) / 4 * 4
}

/// The lanes of one output per column added as ggml adds them, from `slots[s * width + d]` (lane `s mod 8`
/// of accumulator `s / 8`, column `d`): for one accumulator (tinyBLAS's `hsum`, also `hsum_float_8`)
/// `(l₀ + l₄) + (l₂ + l₆)` plus `(l₁ + l₅) + (l₃ + l₇)`; for four (`GGML_F32x8_REDUCE`) the accumulators
/// `(a₀ + a₂) + (a₁ + a₃)` lane by lane, then `(l₀ + l₄) + (l₁ + l₅)` plus `(l₂ + l₆) + (l₃ + l₇)`.
/// Every step adds whole lanes, so it is written per column.
fn reduce_slots<const ACC: usize>(slots: &[f32], out: &mut [f32]) {
    let width = out.len();
    for (d, o) in out.iter_mut().enumerate() {
        let slot = |s: usize| slots[s * width + d];
        let lane = |l: usize| {
            if ACC == 1 {
                slot(l)
            } else {
                (slot(l) + slot(16 + l)) + (slot(8 + l) + slot(24 + l))
            }
        };
        *o = if ACC == 1 {
            ((lane(0) + lane(4)) + (lane(2) + lane(6)))
                + ((lane(1) + lane(5)) + (lane(3) + lane(7)))
        } else {
            ((lane(0) + lane(4)) + (lane(1) + lane(5)))
                + ((lane(2) + lane(6)) + (lane(3) + lane(7)))
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::scaled_values as values;

    #[test]
    fn exp_constants_are_the_c_sources_literals() {
        // (bits, hexadecimal mantissa with 24 fraction bits, binary exponent)
        #[cfg(target_arch = "x86_64")]
        {
            use avx2_consts::*;
            for (bits, mantissa, exponent) in ALL {
                let value = mantissa as f64 * 2f64.powi(exponent - 24);
                assert_eq!(f64::from(f32::from_bits(bits)), value, "{bits:#x}");
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    mod avx2_consts {
        pub(super) const ALL: [(u32, u64, i32); 9] = [
            (0x4B40_0000, 0x1800000, 23),
            (0x3FB8_AA3B, 0x1715476, 0),
            (0x3F31_7200, 0x162e400, -1),
            (0x35BF_BE8E, 0x17f7d1c, -20),
            (0x3C07_2010, 0x10e4020, -7),
            (0x3D2B_9F17, 0x1573e2e, -5),
            (0x3E2A_AF33, 0x1555e66, -3),
            (0x3EFF_FEDB, 0x1fffdb6, -2),
            (0x3F7F_FFF6, 0x1ffffec, -1),
        ];
    }

    #[test]
    fn dot_equals_ggmls_vec_dot_f32_bit_for_bit() {
        if !crate::test_util::ggml_runs_our_vector_arithmetic() {
            return;
        }
        use llama_cpp_sys_2 as sys;
        // SAFETY: `ggml_cpu_init` may be called more than once; the traits are static tables.
        let ggml = unsafe {
            sys::ggml_cpu_init();
            (*sys::ggml_get_type_traits_cpu(sys::GGML_TYPE_F32))
                .vec_dot
                .expect("f32 dot")
        };
        // Every length of rest (0..32) after zero to two groups of 32.
        for n in 1..100usize {
            for seed in 0..8u64 {
                let (x, y) = (values(n, seed, 2.0), values(n, seed + 100, 2.0));
                let mut theirs = 0f32;
                // SAFETY: `x` and `y` hold `n` values; one result.
                unsafe {
                    ggml(
                        n as i32,
                        &mut theirs,
                        0,
                        x.as_ptr().cast(),
                        0,
                        y.as_ptr().cast(),
                        0,
                        1,
                    )
                };
                let ours = dot(&x, &y);
                assert_eq!(
                    ours.to_bits(),
                    theirs.to_bits(),
                    "n {n}, seed {seed}: ours {ours}, ggml {theirs}"
                );
            }
        }
    }

    /// A float64 softmax of `x · scale + mask`.
    fn reference_soft_max(x: &[f32], scale: f32, mask: Option<&[f32]>) -> Vec<f64> {
        let w: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(i, &v)| f64::from(v) * f64::from(scale) + mask.map_or(0.0, |m| f64::from(m[i])))
            .collect();
        let max = w.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = w.iter().map(|v| (v - max).exp()).collect();
        let sum: f64 = e.iter().sum();
        e.iter().map(|v| v / sum).collect()
    }

    #[test]
    fn both_paths_are_within_a_few_ulps_of_a_float64_softmax_and_silu() {
        for simd in [false, simd_available()] {
            for (n, padded) in [(37, 37), (37, 256), (8, 8), (1, 1), (300, 512)] {
                let x = values(n, n as u64, 12.0);
                let mask: Vec<f32> = (0..n)
                    .map(|i| if i % 5 == 3 { f32::NEG_INFINITY } else { 0.0 })
                    .collect();
                for mask in [None, Some(mask.as_slice())] {
                    let mut out = vec![0f32; n];
                    soft_max_row_with(simd, &x, 0.125, mask, padded, &mut out);
                    let expected = reference_soft_max(&x, 0.125, mask);
                    for (a, b) in out.iter().zip(&expected) {
                        assert!(
                            (f64::from(*a) - b).abs() <= 4e-7 * b.max(1e-30) + 1e-45,
                            "simd {simd}, {n}/{padded}: {a} against {b}"
                        );
                    }
                }
            }
            let gate = values(203, 1, 20.0);
            let up = values(203, 2, 3.0);
            let mut out = vec![0f32; 203];
            swiglu_row_with(simd, &gate, &up, &mut out);
            for ((o, &g), &u) in out.iter().zip(&gate).zip(&up) {
                let (g, u) = (f64::from(g), f64::from(u));
                let expected = g / (1.0 + (-g).exp()) * u;
                assert!(
                    (f64::from(*o) - expected).abs() <= 1e-6 * expected.abs() + 1e-30,
                    "simd {simd}: silu({g})·{u} = {o}, expected {expected}"
                );
            }
        }
    }

    #[test]
    fn the_exponential_handles_underflow_and_masked_values() {
        for simd in [false, simd_available()] {
            let x = [f32::NEG_INFINITY, -200.0, -100.0, 0.0];
            let mut out = [0f32; 4];
            soft_max_row_with(simd, &x, 1.0, None, 8, &mut out);
            assert_eq!(out[0], 0.0, "e^-inf");
            assert_eq!(out[1], 0.0, "e^-200 underflows");
            assert!(out[2] >= 0.0 && out[2] < 1e-40, "{}", out[2]);
            assert_eq!(out[3], 1.0);
            let gate = [-200.0, -100.0, -20.0, 0.0, 1.0, 20.0, 88.0, 100.0, 3.0];
            let mut silu = [0f32; 9];
            swiglu_row_with(simd, &gate, &[1.0; 9], &mut silu);
            for (s, &g) in silu.iter().zip(&gate) {
                let g64 = f64::from(g);
                let expected = g64 / (1.0 + (-g64).exp());
                assert!(
                    (f64::from(*s) - expected).abs() <= 1e-6 * expected.abs() + 1e-38,
                    "simd {simd}: silu({g}) = {s}"
                );
            }
        }
    }

    #[test]
    fn dot_and_weighted_sums_are_close_to_float64_sums() {
        for simd in [false, simd_available()] {
            for n in [1, 7, 31, 32, 64, 100] {
                let (x, y) = (values(n, 3, 2.0), values(n, 4, 2.0));
                let exact: f64 = x
                    .iter()
                    .zip(&y)
                    .map(|(a, b)| f64::from(*a) * f64::from(*b))
                    .sum();
                let bound: f64 = x
                    .iter()
                    .zip(&y)
                    .map(|(a, b)| f64::from((a * b).abs()))
                    .sum();
                assert!((f64::from(dot_with(simd, &x, &y)) - exact).abs() <= 1e-6 * bound);
                let width = 13;
                let rows = values(n * width, 5, 1.0);
                let row = |j: usize| &rows[j * width..(j + 1) * width];
                for order in [
                    Order::Tiled,
                    Order::Dot { padded: 256 },
                    Order::Dot { padded: 1 },
                ] {
                    let mut out = vec![0f32; width];
                    weighted_sum(simd, order, &x, row, &mut out);
                    for (d, o) in out.iter().enumerate() {
                        let exact: f64 =
                            (0..n).map(|j| f64::from(x[j]) * f64::from(row(j)[d])).sum();
                        let bound: f64 = (0..n).map(|j| f64::from((x[j] * row(j)[d]).abs())).sum();
                        assert!(
                            (f64::from(*o) - exact).abs() <= 1e-6 * bound,
                            "simd {simd}, {order:?}, n {n}, column {d}: {o} against {exact}"
                        );
                    }
                }
            }
        }
    }
}
