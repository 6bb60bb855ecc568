//! The K-quant formats of Gemma 3 270M Q4_K_M (Q4_K: attention output and half the feed-forward down
//! projections; Q6_K: the other half) in the arithmetic llama.cpp's CPU backend uses for them on x86 with
//! AVX2, bit for bit:
//! - activations in Q8_K, ggml's `quantize_row_q8_K`: 256 values per block, `max` the value of largest
//!   magnitude (the first such; see [`quantize`] for the one exception), `iscale = −127 / max` in f32,
//!   `q = min(127, round_half_even(iscale · x))`, `d = 1 / iscale` kept as f32, and the sums of each 16 `q`;
//! - Q4_K as llama.cpp's `CPU_REPACK` buffers compute it: the exact integers `Σ_j scale_j · (nibbles_j ·
//!   q_j)` and `Σ_j min_j · Σ q_j` over 32-value sub-blocks `j`, each accumulated in one f32 with
//!   `fma(integer, d_w · d_x, acc)` (the first with `d`, the second with `dmin`), and the output
//!   `acc − acc_min`. Rows in complete groups of four (`ggml_gemm_q4_K_8x8_q8_K`, prompts) take one `fma`
//!   per pair of sub-blocks, the other rows (`ggml_gemv_q4_K_8x8_q8_K`, single tokens and a batch's last
//!   1–3 rows) one per super-block: the same batch row can differ in its last bit between the two, as in
//!   llama.cpp. llama.cpp repacks Q4_K weights whose row count is a multiple of 8 (all of Gemma 3's);
//!   [`super::Format::of`] leaves the others to candle;
//! - Q6_K (llama.cpp does not repack it on x86) as ggml's CPU backend multiplies it. A batch of fewer than
//!   8 rows (single tokens) goes through `ggml_vec_dot_q6_K_q8_K` (AVX2): eight i32 lanes per super-block,
//!   lane `k` the exact integer `Σ_c scale · (elements 4k..4k + 4 of each 32-value chunk c, as unsigned
//!   6-bit values, times q)` minus `32 · Σ scale · Σ q` over chunk `k`'s two 16-value groups, accumulated
//!   per lane with `fma(d_w · d_x, lane, acc)` and summed as [`super::hsum_lanes`] sums. A batch of 8 rows
//!   or more (prompts) goes through ggml's tiled K-quant product (`ggml_compute_forward_mul_mat_tiled`, on
//!   by default): per super-block the exact integer `Σ_g scale_g · Σ (q6 − 32) · q` (the sum of those
//!   lanes), and `acc = fma(d_w · integer, d_x, acc)`.

use half::f16;

/// Values per super-block (Q4_K, Q6_K) and per Q8_K activation block.
pub(super) const SUPER_BLOCK: usize = 256;
/// Q8_K block sums per block: one per 16 values.
pub(super) const SUMS: usize = SUPER_BLOCK / 16;
/// Bytes of a Q4_K block: `d: f16, dmin: f16, scales: [u8; 12], qs: [u8; 128]`.
pub(super) const Q4K_BYTES: usize = 144;
/// Bytes of a Q6_K block: `ql: [u8; 128], qh: [u8; 64], scales: [i8; 16], d: f16`.
pub(super) const Q6K_BYTES: usize = 210;

/// The K-quant weight formats computed here.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum KFormat {
    /// Eight 32-value sub-blocks of 4-bit values with 6-bit scales and mins: value = d · scale · nibble −
    /// dmin · min.
    Q4K,
    /// Sixteen 16-value sub-blocks of 6-bit values with 8-bit scales: value = d · scale · (q − 32).
    Q6K,
}

impl KFormat {
    /// Bytes of one block.
    pub(super) fn block_bytes(self) -> usize {
        match self {
            KFormat::Q4K => Q4K_BYTES,
            KFormat::Q6K => Q6K_BYTES,
        }
    }

    /// How many of a batch's first `rows` rows llama.cpp computes with its batch kernel: the complete
    /// groups of four for Q4_K (`gemm`, the others with `gemv`), all of 8 rows or more for Q6_K (tiled, fewer
    /// with `vec_dot`).
    fn batch_rows(self, rows: usize) -> usize {
        match self {
            KFormat::Q4K => rows - rows % 4,
            KFormat::Q6K if rows >= 8 => rows,
            KFormat::Q6K => 0,
        }
    }

    /// How many of a batch's first `rows` rows llama.cpp quantizes as groups of four ([`quantize`]).
    fn positive_tie_rows(self, rows: usize) -> usize {
        match self {
            KFormat::Q4K => rows - rows % 4,
            KFormat::Q6K => 0,
        }
    }
}

/// One output value without SIMD: weight row `weights` with activation row `row`.
pub(super) fn reference_dot(format: KFormat, weights: &[u8], acts: &Q8K, row: usize) -> f32 {
    match format {
        KFormat::Q4K => reference_q4k(weights, acts, row),
        KFormat::Q6K => reference_q6k(weights, acts, row),
    }
}

/// Activation rows in Q8_K.
pub(super) struct Q8K {
    /// `rows × blocks × 256` values.
    pub(super) qs: Vec<i8>,
    /// One f32 scale per block (`1 / iscale`, 0 for a zero block).
    pub(super) d: Vec<f32>,
    /// `rows × blocks × 16` sums of 16 consecutive `qs`.
    pub(super) sums: Vec<i16>,
    /// Blocks per row.
    pub(super) blocks: usize,
    /// Rows `0..batch_rows` are multiplied with the arithmetic of llama.cpp's batch kernel
    /// ([`KFormat::batch_rows`]).
    pub(super) batch_rows: usize,
}

/// Quantizes `x` (rows of `blocks · 256` values, `blocks` > 0) to Q8_K for a `format` product. For Q4_K
/// the rows in complete groups of four are quantized as llama.cpp's repacked product quantizes them
/// (`ggml_quantize_mat_q8_K_4x8`), which differs from `quantize_row_q8_K` in one case only: when a block's
/// largest magnitude occurs as both `m` and `−m`, it takes the positive one, `quantize_row_q8_K` the first.
pub(super) fn quantize(x: &[f32], blocks: usize, format: KFormat) -> Q8K {
    let count = x.len() / SUPER_BLOCK;
    let rows = count / blocks.max(1);
    let grouped_rows = format.positive_tie_rows(rows);
    let mut acts = Q8K {
        qs: vec![0; count * SUPER_BLOCK],
        d: vec![0.0; count],
        sums: vec![0; count * SUMS],
        blocks,
        batch_rows: format.batch_rows(rows),
    };
    #[cfg(target_arch = "x86_64")]
    if super::simd_available() {
        // SAFETY: the features were detected.
        unsafe { avx2::quantize(x, grouped_rows, &mut acts) };
        return acts;
    }
    quantize_blocks(x, grouped_rows, &mut acts);
    acts
}

/// The blocks of [`quantize`], into `acts` (zeroed, sized for `x`).
#[inline(always)]
fn quantize_blocks(x: &[f32], grouped_rows: usize, acts: &mut Q8K) {
    let blocks = acts.blocks.max(1);
    for (b, values) in x.chunks_exact(SUPER_BLOCK).enumerate() {
        let qs = &mut acts.qs[b * SUPER_BLOCK..(b + 1) * SUPER_BLOCK];
        let amax = values.iter().fold(0f32, |m, v| m.max(v.abs()));
        if amax == 0.0 {
            // All zeros (ggml leaves the sums unset; with d = 0 they do not enter any product).
            continue;
        }
        let max = if b / blocks < grouped_rows && values.contains(&amax) {
            amax
        } else {
            values
                .iter()
                .copied()
                .find(|v| v.abs() == amax)
                .unwrap_or(amax)
        };
        let iscale = -127.0 / max;
        for (q, &v) in qs.iter_mut().zip(values) {
            // |iscale · v| <= 127 plus rounding; the cast saturates as ggml's min and packing do.
            *q = (iscale * v).round_ties_even().min(127.0) as i8;
        }
        for (sum, group) in acts.sums[b * SUMS..(b + 1) * SUMS]
            .iter_mut()
            .zip(qs.chunks_exact(16))
        {
            *sum = group.iter().map(|&q| i16::from(q)).sum();
        }
        acts.d[b] = 1.0 / iscale;
    }
}

fn half(bytes: &[u8]) -> f32 {
    f16::from_le_bytes([bytes[0], bytes[1]]).to_f32()
}

/// The eight 6-bit scales and eight 6-bit mins packed in a Q4_K block's 12 `scales` bytes (ggml's
/// `get_scale_min_k4`).
pub(super) fn q4k_scales(packed: &[u8]) -> ([u8; 8], [u8; 8]) {
    let scale = |j: usize| {
        if j < 4 {
            packed[j] & 63
        } else {
            (packed[j + 4] & 0x0F) | ((packed[j - 4] >> 6) << 4)
        }
    };
    let min = |j: usize| {
        if j < 4 {
            packed[j + 4] & 63
        } else {
            (packed[j + 4] >> 4) | ((packed[j] >> 6) << 4)
        }
    };
    (std::array::from_fn(scale), std::array::from_fn(min))
}

/// `Σ_j min_j · (sum of sub-block j's q)` over sub-blocks `j` of a Q8_K block's sums (two per 32-value
/// sub-block).
#[inline]
fn q4k_offset(mins: &[u8; 8], sums: &[i16], j: std::ops::Range<usize>) -> i32 {
    j.map(|j| i32::from(mins[j]) * (i32::from(sums[2 * j]) + i32::from(sums[2 * j + 1])))
        .sum()
}

/// One Q4_K output without SIMD (weight row `weights`, activation row `row`), as the module header says.
fn reference_q4k(weights: &[u8], acts: &Q8K, row: usize) -> f32 {
    let pairs = row < acts.batch_rows;
    let (mut acc, mut acc_min) = (0f32, 0f32);
    for b in 0..acts.blocks {
        let block = &weights[b * Q4K_BYTES..(b + 1) * Q4K_BYTES];
        let a = row * acts.blocks + b;
        let y = &acts.qs[a * SUPER_BLOCK..(a + 1) * SUPER_BLOCK];
        let sums = &acts.sums[a * SUMS..(a + 1) * SUMS];
        let (scales, mins) = q4k_scales(&block[4..16]);
        let (scale, scale_min) = (
            half(&block[0..2]) * acts.d[a],
            half(&block[2..4]) * acts.d[a],
        );
        let (mut dot, mut offset) = (0i32, 0i32);
        for c in 0..4 {
            // Sub-blocks 2c (low nibbles) and 2c + 1 (high nibbles) share 32 bytes.
            let qs = &block[16 + 32 * c..16 + 32 * c + 32];
            for (j, high) in [(2 * c, false), (2 * c + 1, true)] {
                let sub: i32 = (0..32)
                    .map(|l| {
                        let nibble = if high { qs[l] >> 4 } else { qs[l] & 0x0F };
                        i32::from(nibble) * i32::from(y[32 * j + l])
                    })
                    .sum();
                dot += i32::from(scales[j]) * sub;
                offset +=
                    i32::from(mins[j]) * (i32::from(sums[2 * j]) + i32::from(sums[2 * j + 1]));
            }
            if pairs {
                acc = scale.mul_add(dot as f32, acc);
                acc_min = scale_min.mul_add(offset as f32, acc_min);
                (dot, offset) = (0, 0);
            }
        }
        if !pairs {
            acc = scale.mul_add(dot as f32, acc);
            acc_min = scale_min.mul_add(offset as f32, acc_min);
        }
    }
    acc - acc_min
}

/// The 256 values of a Q6_K block as unsigned 6-bit integers (the −32 aside), in element order (ggml's
/// `dequantize_row_q6_K`).
fn q6k_values(block: &[u8]) -> [i32; SUPER_BLOCK] {
    let (ql, qh) = (&block[..128], &block[128..192]);
    std::array::from_fn(|e| {
        let (half, r) = (e / 128, e % 128);
        let (quarter, l) = (r / 32, r % 32);
        let low = ql[64 * half + 32 * (quarter % 2) + l];
        let low = if quarter < 2 { low & 0x0F } else { low >> 4 };
        let high = (qh[32 * half + l] >> (2 * quarter)) & 3;
        i32::from(low | (high << 4))
    })
}

/// One Q6_K output without SIMD, as the module header says.
fn reference_q6k(weights: &[u8], acts: &Q8K, row: usize) -> f32 {
    let tiled = row < acts.batch_rows;
    let mut lanes = [0f32; super::LANES];
    let mut acc = 0f32;
    for b in 0..acts.blocks {
        let block = &weights[b * Q6K_BYTES..(b + 1) * Q6K_BYTES];
        let a = row * acts.blocks + b;
        let y = &acts.qs[a * SUPER_BLOCK..(a + 1) * SUPER_BLOCK];
        let sums = &acts.sums[a * SUMS..(a + 1) * SUMS];
        let scales: [i32; 16] = std::array::from_fn(|i| i32::from(block[192 + i] as i8));
        let w = q6k_values(block);
        let dw = half(&block[208..210]);
        if tiled {
            let int: i32 = (0..SUPER_BLOCK)
                .map(|i| scales[i / 16] * (w[i] - 32) * i32::from(y[i]))
                .sum();
            acc = (dw * int as f32).mul_add(acts.d[a], acc);
            continue;
        }
        let d = acts.d[a] * dw;
        for (k, lane) in lanes.iter_mut().enumerate() {
            let mut int = 0i32;
            for c in 0..8 {
                let dot: i32 = (32 * c + 4 * k..32 * c + 4 * k + 4)
                    .map(|i| w[i] * i32::from(y[i]))
                    .sum();
                int += scales[2 * c + k / 4] * dot;
            }
            int -= 32
                * (i32::from(sums[2 * k]) * scales[2 * k]
                    + i32::from(sums[2 * k + 1]) * scales[2 * k + 1]);
            *lane = d.mul_add(int as f32, *lane);
        }
    }
    if tiled { acc } else { super::hsum_lanes(lanes) }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use std::arch::x86_64::*;

    use half::f16;

    use super::{KFormat, Q4K_BYTES, Q6K_BYTES, Q8K, SUMS, SUPER_BLOCK};

    /// One output value, as [`super::reference_dot`] computes it: weight row `weights`, activation row `row`.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(crate) unsafe fn dot(format: KFormat, weights: &[u8], acts: &Q8K, row: usize) -> f32 {
        assert!(weights.len() >= acts.blocks * format.block_bytes());
        let end = (row + 1) * acts.blocks;
        assert!(
            acts.d.len() >= end
                && acts.qs.len() >= end * SUPER_BLOCK
                && acts.sums.len() >= end * SUMS
        );
        // SAFETY: the blocks of the weight row and the activation row exist (asserted above); the
        // features are the caller's.
        unsafe {
            match format {
                KFormat::Q4K if row < acts.batch_rows => {
                    q4k_row::<true>(weights.as_ptr(), acts, row)
                }
                KFormat::Q4K => q4k_row::<false>(weights.as_ptr(), acts, row),
                KFormat::Q6K if row < acts.batch_rows => {
                    q6k_row::<true>(weights.as_ptr(), acts, row)
                }
                KFormat::Q6K => q6k_row::<false>(weights.as_ptr(), acts, row),
            }
        }
    }

    /// [`super::quantize`]'s block loop with AVX2 available (the rounding compiles to one instruction
    /// instead of a call).
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn quantize(x: &[f32], grouped_rows: usize, acts: &mut Q8K) {
        super::quantize_blocks(x, grouped_rows, acts);
    }

    /// The sum of eight i32 lanes (exact).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn hsum_i32(x: __m256i) -> i32 {
        let r = _mm_add_epi32(_mm256_extracti128_si256::<1>(x), _mm256_castsi256_si128(x));
        let r = _mm_add_epi32(r, _mm_unpackhi_epi64(r, r));
        let r = _mm_add_epi32(r, _mm_shuffle_epi32::<1>(r));
        _mm_cvtsi128_si32(r)
    }

    /// One Q4_K output (weight row at `weights`) for activation row `row`, as
    /// [`super::reference_q4k`] computes it: with `PAIRS` one `fma` per pair of sub-blocks (rows in groups
    /// of four), else one per super-block.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C; `weights` points at `acts.blocks` Q4_K blocks; `acts` holds row `row`
    /// (as [`dot`] asserts).
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn q4k_row<const PAIRS: bool>(weights: *const u8, acts: &Q8K, row: usize) -> f32 {
        let low = _mm256_set1_epi8(0x0F);
        let (mut acc, mut acc_min) = (0f32, 0f32);
        for b in 0..acts.blocks {
            let a = row * acts.blocks + b;
            // SAFETY: block `b` of the row and activation block `a` exist (the caller's contract).
            unsafe {
                let block = weights.wrapping_add(b * Q4K_BYTES);
                let ys = acts.qs.as_ptr().wrapping_add(a * SUPER_BLOCK);
                let (scales, mins) =
                    super::q4k_scales(std::slice::from_raw_parts(block.add(4), 12));
                let sums = std::slice::from_raw_parts(acts.sums.as_ptr().add(a * SUMS), SUMS);
                let dx = *acts.d.as_ptr().add(a);
                let scale = f16::from_bits(block.cast::<u16>().read_unaligned()).to_f32() * dx;
                let scale_min =
                    f16::from_bits(block.add(2).cast::<u16>().read_unaligned()).to_f32() * dx;
                let mut sum = _mm256_setzero_si256();
                for c in 0..4 {
                    let bits = _mm256_lddqu_si256(block.wrapping_add(16 + 32 * c).cast());
                    let lo = _mm256_and_si256(bits, low);
                    let hi = _mm256_and_si256(_mm256_srli_epi16::<4>(bits), low);
                    let y0 = _mm256_lddqu_si256(ys.wrapping_add(64 * c).cast());
                    let y1 = _mm256_lddqu_si256(ys.wrapping_add(64 * c + 32).cast());
                    // Pairs of nibble · q fit in i16 (|q| <= 128); the scale multiplies in i32.
                    let p0 = _mm256_madd_epi16(
                        _mm256_maddubs_epi16(lo, y0),
                        _mm256_set1_epi16(i16::from(scales[2 * c])),
                    );
                    let p1 = _mm256_madd_epi16(
                        _mm256_maddubs_epi16(hi, y1),
                        _mm256_set1_epi16(i16::from(scales[2 * c + 1])),
                    );
                    if PAIRS {
                        let dot = hsum_i32(_mm256_add_epi32(p0, p1));
                        let offset = super::q4k_offset(&mins, sums, 2 * c..2 * c + 2);
                        acc = scale.mul_add(dot as f32, acc);
                        acc_min = scale_min.mul_add(offset as f32, acc_min);
                    } else {
                        sum = _mm256_add_epi32(sum, _mm256_add_epi32(p0, p1));
                    }
                }
                if !PAIRS {
                    let offset = super::q4k_offset(&mins, sums, 0..8);
                    acc = scale.mul_add(hsum_i32(sum) as f32, acc);
                    acc_min = scale_min.mul_add(offset as f32, acc_min);
                }
            }
        }
        acc - acc_min
    }

    /// One Q6_K output (weight row at `weights`) for activation row `row`, as
    /// [`super::reference_q6k`] computes it: ggml's AVX2 `vec_dot_q6_K_q8_K`, or with `TILED` its tiled
    /// product (one `fma` per super-block of the sum of the same integer lanes).
    ///
    /// # Safety
    /// As [`q4k_row`], with Q6_K blocks.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn q6k_row<const TILED: bool>(weights: *const u8, acts: &Q8K, row: usize) -> f32 {
        let m3 = _mm256_set1_epi8(3);
        let m15 = _mm256_set1_epi8(15);
        let mut acc = _mm256_setzero_ps();
        let mut tiled = 0f32;
        for b in 0..acts.blocks {
            let a = row * acts.blocks + b;
            // SAFETY: block `b` of the row and activation block `a` exist (the caller's contract).
            unsafe {
                let block = weights.wrapping_add(b * Q6K_BYTES);
                let ys = acts.qs.as_ptr().wrapping_add(a * SUPER_BLOCK);
                let scales = block.add(192).cast::<i8>();
                let dw = f16::from_bits(block.add(208).cast::<u16>().read_unaligned()).to_f32();
                let dx = *acts.d.as_ptr().add(a);
                let scales16 = _mm256_cvtepi8_epi16(_mm_lddqu_si128(scales.cast()));
                let sums = _mm256_lddqu_si256(acts.sums.as_ptr().add(a * SUMS).cast());
                let offset = _mm256_slli_epi32::<5>(_mm256_madd_epi16(sums, scales16));
                let mut sum = _mm256_setzero_si256();
                for j in 0..2 {
                    let bits1 = _mm256_lddqu_si256(block.add(64 * j).cast());
                    let bits2 = _mm256_lddqu_si256(block.add(64 * j + 32).cast());
                    let high = _mm256_lddqu_si256(block.add(128 + 32 * j).cast());
                    let h0 = _mm256_slli_epi16::<4>(_mm256_and_si256(high, m3));
                    let h1 = _mm256_slli_epi16::<2>(_mm256_and_si256(high, _mm256_set1_epi8(12)));
                    let h2 = _mm256_and_si256(high, _mm256_set1_epi8(48));
                    let h3 = _mm256_srli_epi16::<2>(_mm256_and_si256(
                        high,
                        _mm256_set1_epi8(0xC0_u8 as i8),
                    ));
                    let quarters = [
                        _mm256_or_si256(_mm256_and_si256(bits1, m15), h0),
                        _mm256_or_si256(_mm256_and_si256(bits2, m15), h1),
                        _mm256_or_si256(_mm256_and_si256(_mm256_srli_epi16::<4>(bits1), m15), h2),
                        _mm256_or_si256(_mm256_and_si256(_mm256_srli_epi16::<4>(bits2), m15), h3),
                    ];
                    for (i, q) in quarters.into_iter().enumerate() {
                        let c = 4 * j + i;
                        let y = _mm256_lddqu_si256(ys.wrapping_add(32 * c).cast());
                        // Lanes 0–3 (elements 0–15) take the chunk's first scale, lanes 4–7 its second.
                        let scale = _mm256_set_m128i(
                            _mm_set1_epi16(i16::from(*scales.add(2 * c + 1))),
                            _mm_set1_epi16(i16::from(*scales.add(2 * c))),
                        );
                        let p = _mm256_madd_epi16(_mm256_maddubs_epi16(q, y), scale);
                        sum = _mm256_add_epi32(sum, p);
                    }
                }
                sum = _mm256_sub_epi32(sum, offset);
                if TILED {
                    tiled = (dw * hsum_i32(sum) as f32).mul_add(dx, tiled);
                } else {
                    acc = _mm256_fmadd_ps(_mm256_set1_ps(dx * dw), _mm256_cvtepi32_ps(sum), acc);
                }
            }
        }
        if TILED {
            tiled
        } else {
            // SAFETY: the features are the caller's.
            unsafe { super::super::avx2::hsum(acc) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{Ggml, values};
    use super::super::{Format, QLinear, simd_available};
    use super::*;
    use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
    use candle_core::{Device, Module, Tensor};
    use llama_cpp_sys_2 as sys;

    fn format_of(dtype: GgmlDType) -> KFormat {
        match Format::of(dtype, 8) {
            Some(Format::K(format)) => format,
            other => panic!("{dtype:?} is {other:?}"),
        }
    }

    /// Activations with the edge cases of Q8_K: an all-zero block (row 0's first), a block whose largest
    /// magnitude occurs as `−m` before `m` (row 0's second and the last row's first: one in a group of four
    /// rows, one not), and values spread over several magnitudes.
    fn activations(rows: usize, inputs: usize) -> Vec<f32> {
        let mut x = values(rows * inputs, 11);
        for (i, v) in x.iter_mut().enumerate() {
            *v *= [1.0, 0.01, 30.0, 0.3][i / 64 % 4];
        }
        x[..SUPER_BLOCK].fill(0.0);
        let tie = |x: &mut [f32]| {
            x[3] = -100.0;
            x[70] = 100.0;
        };
        if inputs >= 2 * SUPER_BLOCK {
            tie(&mut x[SUPER_BLOCK..2 * SUPER_BLOCK]);
        }
        if rows > 1 {
            let last = (rows - 1) * inputs;
            tie(&mut x[last..last + SUPER_BLOCK]);
        }
        x
    }

    /// ggml's `mul_mat` of the `dtype` weights `bytes` (`outputs × inputs`) with `x` (rows of `inputs`),
    /// computed by ggml's CPU backend on one thread with the weights in the buffer llama.cpp puts them in:
    /// `CPU_REPACK` when `repack` (llama.cpp's first choice, which takes Q4_K on AVX2), else a plain CPU
    /// buffer.
    fn ggml_mul_mat(
        dtype: sys::ggml_type,
        bytes: &[u8],
        (outputs, inputs): (usize, usize),
        x: &[f32],
        repack: bool,
    ) -> Vec<f32> {
        let rows = x.len() / inputs;
        // SAFETY: two private no-alloc contexts whose tensors are allocated in backend buffers before
        // they are written; every write and read stays within a tensor's size; all freed at the end.
        unsafe {
            sys::ggml_cpu_init();
            let reg = sys::ggml_backend_cpu_reg();
            let buft = if repack {
                let get = sys::ggml_backend_reg_get_proc_address(
                    reg,
                    c"ggml_backend_dev_get_extra_bufts".as_ptr(),
                );
                assert!(
                    !get.is_null(),
                    "ggml's CPU backend lists no extra buffer types"
                );
                let get: unsafe extern "C" fn(
                    sys::ggml_backend_dev_t,
                )
                    -> *mut sys::ggml_backend_buffer_type_t = std::mem::transmute(get);
                let list = get(sys::ggml_backend_reg_dev_get(reg, 0));
                let mut i = 0;
                loop {
                    let buft = *list.add(i);
                    assert!(
                        !buft.is_null(),
                        "this llama.cpp build has no CPU_REPACK buffers"
                    );
                    if std::ffi::CStr::from_ptr(sys::ggml_backend_buft_name(buft)) == c"CPU_REPACK"
                    {
                        break buft;
                    }
                    i += 1;
                }
            } else {
                sys::ggml_backend_cpu_buffer_type()
            };
            let params = sys::ggml_init_params {
                mem_size: 8 * sys::ggml_tensor_overhead() + sys::ggml_graph_overhead(),
                mem_buffer: std::ptr::null_mut(),
                no_alloc: true,
            };
            let weights_ctx = sys::ggml_init(params);
            let ctx = sys::ggml_init(params);
            assert!(!weights_ctx.is_null() && !ctx.is_null());
            let w = sys::ggml_new_tensor_2d(weights_ctx, dtype, inputs as i64, outputs as i64);
            let weights_buffer = sys::ggml_backend_alloc_ctx_tensors_from_buft(weights_ctx, buft);
            assert!(!weights_buffer.is_null());
            sys::ggml_backend_tensor_set(w, bytes.as_ptr().cast(), 0, bytes.len());
            let a = sys::ggml_new_tensor_2d(ctx, sys::GGML_TYPE_F32, inputs as i64, rows as i64);
            let out = sys::ggml_mul_mat(ctx, w, a);
            let buffer = sys::ggml_backend_alloc_ctx_tensors_from_buft(
                ctx,
                sys::ggml_backend_cpu_buffer_type(),
            );
            assert!(!buffer.is_null());
            sys::ggml_backend_tensor_set(a, x.as_ptr().cast(), 0, 4 * x.len());
            let graph = sys::ggml_new_graph(ctx);
            sys::ggml_build_forward_expand(graph, out);
            let backend = sys::ggml_backend_cpu_init();
            sys::ggml_backend_cpu_set_n_threads(backend, 1);
            assert_eq!(
                sys::ggml_backend_graph_compute(backend, graph),
                sys::GGML_STATUS_SUCCESS
            );
            let mut values = vec![0f32; rows * outputs];
            sys::ggml_backend_tensor_get(out, values.as_mut_ptr().cast(), 0, 4 * values.len());
            sys::ggml_backend_free(backend);
            sys::ggml_backend_buffer_free(buffer);
            sys::ggml_backend_buffer_free(weights_buffer);
            sys::ggml_free(ctx);
            sys::ggml_free(weights_ctx);
            values
        }
    }

    /// Our product against llama.cpp's for `dtype` at a shape: every output bit for bit; for Q6_K also the
    /// activations against ggml's `quantize_row_q8_K` and each output against `vec_dot_q6_K_q8_K`.
    fn compare_with_ggml(dtype: GgmlDType, outputs: usize, inputs: usize, rows: usize) {
        let format = format_of(dtype);
        let device = Device::Cpu;
        let w = Tensor::from_vec(values(outputs * inputs, 7), (outputs, inputs), &device).unwrap();
        let q = QTensor::quantize(&w, dtype).unwrap();
        let bytes = q.data().unwrap().to_vec();
        let ours = QLinear::from_qtensor(q).unwrap();
        assert!(matches!(ours, QLinear::Simd(_)), "{dtype:?}");
        let x = activations(rows, inputs);
        let got = ours
            .forward(&Tensor::from_vec(x.clone(), (rows, inputs), &device).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let (ggml_type, repack) = match format {
            KFormat::Q4K => (sys::GGML_TYPE_Q4_K, true),
            KFormat::Q6K => (sys::GGML_TYPE_Q6_K, false),
        };
        let expected = ggml_mul_mat(ggml_type, &bytes, (outputs, inputs), &x, repack);
        for (i, (a, b)) in got.iter().zip(&expected).enumerate() {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "{dtype:?} {outputs}x{inputs}, row {}, output {}: ours {a}, ggml {b}",
                i / outputs,
                i % outputs
            );
        }
        let ggml = Ggml::of(Format::K(format));
        let blocks = inputs / SUPER_BLOCK;
        let mut acts = vec![0u8; rows * blocks * ggml.act_block_bytes];
        // SAFETY: `acts` holds the quantized blocks of all rows.
        unsafe { (ggml.quantize)(x.as_ptr(), acts.as_mut_ptr().cast(), x.len() as i64) };
        let row_bytes = blocks * format.block_bytes();
        if format == KFormat::Q6K {
            let mine = quantize(&x, blocks, format);
            for (i, block) in acts.chunks_exact(ggml.act_block_bytes).enumerate() {
                let d = f32::from_le_bytes(block[..4].try_into().unwrap());
                assert_eq!(d.to_bits(), mine.d[i].to_bits(), "d of block {i}");
                if d == 0.0 {
                    // ggml leaves a zero block's sums unset.
                    continue;
                }
                let qs: Vec<i8> = block[4..260].iter().map(|&b| b as i8).collect();
                assert_eq!(
                    &mine.qs[i * SUPER_BLOCK..(i + 1) * SUPER_BLOCK],
                    &qs[..],
                    "qs {i}"
                );
                let sums: Vec<i16> = block[260..]
                    .chunks_exact(2)
                    .map(|b| i16::from_le_bytes([b[0], b[1]]))
                    .collect();
                assert_eq!(&mine.sums[i * SUMS..(i + 1) * SUMS], &sums[..], "sums {i}");
            }
        }
        // ggml's plain dot product of the format: the one llama.cpp runs for Q6_K; for Q4_K only without
        // repacking, which llama.cpp does not do here (its arithmetic differs: counted, not asserted).
        let mut plain_differs = 0;
        for r in 0..rows {
            for o in 0..outputs {
                let mut value = 0f32;
                // SAFETY: weight row `o` and activation row `r` lie inside their buffers.
                unsafe {
                    (ggml.dot)(
                        inputs as i32,
                        &mut value,
                        0,
                        bytes.as_ptr().add(o * row_bytes).cast(),
                        0,
                        acts.as_ptr().add(r * blocks * ggml.act_block_bytes).cast(),
                        0,
                        1,
                    );
                }
                let ours = got[r * outputs + o];
                if format == KFormat::Q6K && rows < 8 {
                    assert_eq!(ours.to_bits(), value.to_bits(), "Q6_K vec_dot {r} {o}");
                } else {
                    plain_differs += usize::from(ours.to_bits() != value.to_bits());
                }
            }
        }
        eprintln!(
            "{dtype:?} {outputs}x{inputs}x{rows}: ggml's plain vec_dot differs on {plain_differs} of {} \
             outputs",
            rows * outputs
        );
    }

    /// Single rows, batches with and without complete groups of four, batches of 8 or more rows (Q6_K's
    /// tiled product), and one past its 256-row window.
    const SHAPES: [(usize, usize, usize); 7] = [
        (64, 1024, 5),
        (16, 2048, 1),
        (8, 256, 4),
        (24, 512, 9),
        (40, 512, 2),
        (16, 2048, 8),
        (8, 512, 260),
    ];

    #[test]
    fn k_quant_products_equal_llama_cpps_bit_for_bit() {
        if !simd_available() {
            eprintln!("skipped: this CPU has no AVX2, FMA and F16C");
            return;
        }
        assert!(
            Ggml::follows_avx2(),
            "this CPU has AVX2, FMA and F16C but the linked llama.cpp build does not use them"
        );
        for dtype in [GgmlDType::Q4K, GgmlDType::Q6K] {
            for (outputs, inputs, rows) in SHAPES {
                compare_with_ggml(dtype, outputs, inputs, rows);
            }
        }
        // Gemma 3 270M's attention output (1024 -> 640) on a prompt-sized batch.
        compare_with_ggml(GgmlDType::Q4K, 640, 1024, 7);
    }

    #[test]
    fn k_quant_products_equal_the_scalar_reference_bit_for_bit() {
        for dtype in [GgmlDType::Q4K, GgmlDType::Q6K] {
            let format = format_of(dtype);
            for (outputs, inputs, rows) in SHAPES {
                let w =
                    Tensor::from_vec(values(outputs * inputs, 3), (outputs, inputs), &Device::Cpu)
                        .unwrap();
                let q = QTensor::quantize(&w, dtype).unwrap();
                let bytes = q.data().unwrap().to_vec();
                let layer = QLinear::from_qtensor(q).unwrap();
                let x = activations(rows, inputs);
                let acts = quantize(&x, inputs / SUPER_BLOCK, format);
                let got = layer
                    .forward(&Tensor::from_vec(x, (rows, inputs), &Device::Cpu).unwrap())
                    .unwrap()
                    .to_vec2::<f32>()
                    .unwrap();
                let row_bytes = inputs / SUPER_BLOCK * format.block_bytes();
                for (r, got) in got.iter().enumerate() {
                    for (o, value) in got.iter().enumerate() {
                        let weights = &bytes[o * row_bytes..(o + 1) * row_bytes];
                        let expected = reference_dot(format, weights, &acts, r);
                        assert_eq!(value.to_bits(), expected.to_bits(), "{dtype:?} {r} {o}");
                    }
                }
            }
        }
    }

    /// Q8_K's rounding: `−127 / max` with the sign of the largest magnitude (the first; in a group of four
    /// rows the positive one on a tie), ties of the products to even, `d = 1 / iscale`, sums of 16, zeros.
    #[test]
    fn q8_k_rounds_as_ggml_does() {
        let mut x = vec![0f32; 3 * SUPER_BLOCK];
        x[0] = -127.0;
        x[1] = 2.5;
        x[2] = 3.5;
        x[3] = 127.0;
        x[SUPER_BLOCK] = 0.5;
        let plain = quantize(&x, 3, KFormat::Q6K);
        // −127 comes first: iscale = 1.
        assert_eq!(&plain.qs[..4], &[-127, 2, 4, 127]);
        assert_eq!(plain.d[0], 1.0);
        assert_eq!(plain.sums[0], -127 + 2 + 4 + 127);
        assert_eq!(plain.qs[SUPER_BLOCK], -127);
        assert_eq!(plain.d[1], 1.0 / (-127.0f32 / 0.5));
        assert!(plain.d[2] == 0.0 && plain.qs[2 * SUPER_BLOCK..].iter().all(|&q| q == 0));
        // The same row as part of a group of four: the tie goes to 127, iscale = −1.
        let grouped = quantize(
            &[x.clone(), x.clone(), x.clone(), x].concat(),
            3,
            KFormat::Q4K,
        );
        assert_eq!(&grouped.qs[..4], &[127, -2, -4, -127]);
        assert_eq!(grouped.d[0], -1.0);
        assert_eq!(grouped.sums[0], -6);
        let mut tie = vec![0f32; SUPER_BLOCK];
        tie[0] = -2.0;
        tie[1] = 2.0;
        assert_eq!(quantize(&tie, 1, KFormat::Q4K).d[0], 1.0 / (-127.0 / -2.0));
        let four = tie.repeat(4);
        assert_eq!(quantize(&four, 1, KFormat::Q4K).d[3], 1.0 / (-127.0 / 2.0));
        assert_eq!(quantize(&four, 1, KFormat::Q6K).d[3], 1.0 / (-127.0 / -2.0));
    }

    /// Against candle's own K-quant product on the same weights (its Q8_K rounding and summation order
    /// differ): within the 8-bit rounding.
    #[test]
    fn k_quant_products_agree_with_candles_within_the_8_bit_rounding() {
        for dtype in [GgmlDType::Q4K, GgmlDType::Q6K] {
            let (outputs, inputs, rows) = (48, 1024, 3);
            let device = Device::Cpu;
            let w =
                Tensor::from_vec(values(outputs * inputs, 5), (outputs, inputs), &device).unwrap();
            let q = || QTensor::quantize(&w, dtype).unwrap();
            let x = Tensor::from_vec(values(rows * inputs, 13), (rows, inputs), &device).unwrap();
            let ours = QLinear::from_qtensor(q()).unwrap();
            assert!(matches!(ours, QLinear::Simd(_)));
            let ours = ours.forward(&x).unwrap();
            let theirs = QMatMul::from_qtensor(q()).unwrap().forward(&x).unwrap();
            let exact = x
                .matmul(&q().dequantize(&device).unwrap().t().unwrap())
                .unwrap();
            let [ours, theirs, exact] =
                [ours, theirs, exact].map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let largest = exact.iter().fold(0f32, |m, v| m.max(v.abs()));
            for ((a, b), e) in ours.iter().zip(&theirs).zip(&exact) {
                assert!(
                    (a - e).abs() < 0.02 * largest,
                    "{dtype:?}: ours {a}, exact {e}"
                );
                assert!(
                    (a - b).abs() < 0.01 * largest,
                    "{dtype:?}: ours {a}, candle {b}"
                );
            }
        }
    }
}
