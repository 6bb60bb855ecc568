//! Quantized matrix products for the GGUF formats that decide most of a decoding step on x86: Q4_1
//! (every layer of SmolLM2-135M Q4_1), Q5_0 (the query, key and feed-forward gate/up weights of Gemma 3
//! 270M Q4_K_M), Q8_0 (both models' output layer) and the K-quants Q4_K and Q6_K (Gemma 3's attention
//! output and feed-forward down projections, in [`k_quants`]). candle 0.11.1 multiplies Q4_1 and Q5_0 with
//! scalar code on x86; profiling SmolLM2 through candle put most of a decoding step in
//! `BlockQ4_1::vec_dot_unopt`.
//!
//! [`QLinear`] computes `x · Wᵀ` in the arithmetic of ggml's AVX2 code (the CPU backend of llama.cpp, and
//! llamafile's tinyBLAS, which follows the same per-output arithmetic for Q5_0 and Q8_0), bit for bit:
//! - each activation row is quantized to 8 bits per 32-value block, Q8_1 for Q4_1 weights and Q8_0 for the
//!   others: `d = max|x| / 127` stored as f16, `q = x · (127 / max|x|)` rounded half to even, and Q8_1's
//!   `s = f16(d · Σq)` with the unrounded `d`;
//! - one output value keeps eight f32 lanes; lane `k` takes the exact integer dot product of elements
//!   `4k..4k + 4` of each block and accumulates `fma(d_w · d_x, dot, lane)` block after block; the lanes are
//!   then summed as ggml sums them (`(l_k + l_{k+4})`, pairs, last pair), and for Q4_1 a separately
//!   accumulated `Σ fma(m_w, s_x)` is added.
//!
//! The K-quants follow their own arithmetic (256-value super-blocks, Q8_K activations): see [`k_quants`].
//!
//! Why the same arithmetic and not just a fast one: both backends round every quantized product's input to
//! 8 bits, and that rounding turns a difference in the last bit of an input into a difference of one unit
//! of the 8-bit scale, which the next layers amplify (tenths of a logit on SmolLM2). In ggml's arithmetic
//! these products add no difference of their own. The unit tests compare against ggml's own functions
//! (linked in through llama.cpp) bit for bit, against a scalar reference of the same arithmetic
//! ([`reference_dot`], also the path of the columns past the last group of four) and against candle's
//! product within a bound.
//!
//! Rows are computed independently, so a batch gives what its rows give one by one. Used when the CPU has
//! AVX2, FMA and F16C (checked at run time, no `target-cpu` flag needed); other formats, other CPUs and GPU
//! devices use candle's `QMatMul`. Work is split over candle's CPU thread pool (the threads candle uses for
//! its own products), four output columns at a time; the four share each activation block's load and the
//! conversion of their scales.

use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Module, Result, Shape, Tensor};
use half::f16;

mod k_quants;

use k_quants::{KFormat, SUPER_BLOCK};

/// Values per quantization block (Q4_1, Q5_0, Q8_0, Q8_1).
const BLOCK: usize = 32;
/// Output columns one work item computes together.
const COLUMNS: usize = 4;
/// f32 lanes of an AVX register: the partial sums ggml keeps per output value.
const LANES: usize = 8;

/// The weight formats [`QLinear`] computes itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    /// 32-value blocks.
    Blocks(BlockFormat),
    /// 256-value super-blocks ([`k_quants`]).
    K(KFormat),
}

impl Format {
    /// The format of `dtype` weights with `rows` rows, when this module computes it. Q4_K only with a row
    /// count that is a multiple of 8: llama.cpp repacks those and multiplies them in the arithmetic
    /// [`k_quants`] follows, the others in another (`vec_dot_q4_K_q8_K`), left to candle here.
    fn of(dtype: GgmlDType, rows: usize) -> Option<Self> {
        match dtype {
            GgmlDType::Q4_1 => Some(Format::Blocks(BlockFormat::Q4_1)),
            GgmlDType::Q5_0 => Some(Format::Blocks(BlockFormat::Q5_0)),
            GgmlDType::Q8_0 => Some(Format::Blocks(BlockFormat::Q8_0)),
            GgmlDType::Q4K if rows.is_multiple_of(8) => Some(Format::K(KFormat::Q4K)),
            GgmlDType::Q6K => Some(Format::K(KFormat::Q6K)),
            _ => None,
        }
    }

    /// Values of one block.
    fn block_values(self) -> usize {
        match self {
            Format::Blocks(_) => BLOCK,
            Format::K(_) => SUPER_BLOCK,
        }
    }

    /// Bytes of one block.
    fn block_bytes(self) -> usize {
        match self {
            Format::Blocks(f) => f.block_bytes(),
            Format::K(f) => f.block_bytes(),
        }
    }
}

/// The formats of 32-value blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BlockFormat {
    /// `d: f16, m: f16, qs: [u8; 16]`: value = d · nibble + m; activations in Q8_1.
    Q4_1,
    /// `d: f16, qh: [u8; 4], qs: [u8; 16]`: value = d · (nibble | fifth bit << 4 − 16); activations in Q8_0.
    Q5_0,
    /// `d: f16, qs: [i8; 32]`: value = d · q; activations in Q8_0. candle has an AVX2 product for it, but
    /// with activations rounded its own way (half away from zero, `1 / d` as the multiplier).
    Q8_0,
}

impl BlockFormat {
    /// Bytes of one block.
    fn block_bytes(self) -> usize {
        match self {
            BlockFormat::Q4_1 => 20,
            BlockFormat::Q5_0 => 22,
            BlockFormat::Q8_0 => 34,
        }
    }

    /// The activations' format carries `s = d · Σq` (Q8_1).
    fn with_sums(self) -> bool {
        self == BlockFormat::Q4_1
    }
}

/// Whether this CPU runs the kernels of this module (AVX2, FMA and F16C, detected once).
pub(crate) fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVAILABLE.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A linear layer without bias over quantized weights of shape (out, in): `forward(x)` is `x · Wᵀ` over
/// the last dimension of `x`.
#[derive(Clone, Debug)]
pub(crate) enum QLinear {
    /// candle's product (formats this module does not compute, other CPUs, GPU devices).
    Candle(QMatMul),
    /// This module's product.
    Simd(SimdWeights),
}

impl QLinear {
    /// The layer over `weights`, on this module's kernels when they apply.
    pub(crate) fn from_qtensor(weights: QTensor) -> Result<Self> {
        Self::from_arc(Arc::new(weights))
    }

    /// The same over shared weights (an output layer tied to the embedding table).
    pub(crate) fn from_arc(weights: Arc<QTensor>) -> Result<Self> {
        if let Ok((rows, columns)) = weights.shape().dims2()
            && let Some(format) = Format::of(weights.dtype(), rows)
            && matches!(weights.device(), Device::Cpu)
            && simd_available()
            && columns.is_multiple_of(format.block_values())
            && columns > 0
            && rows > 0
        {
            return Ok(QLinear::Simd(SimdWeights {
                weights,
                format,
                outputs: rows,
                inputs: columns,
            }));
        }
        Ok(QLinear::Candle(QMatMul::from_arc(weights)?))
    }
}

impl Module for QLinear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            QLinear::Candle(m) => m.forward(x),
            QLinear::Simd(w) if x.dtype() == DType::F32 => x.apply_op1_no_bwd(w),
            // F16/BF16 activations: candle's product on the same weights.
            QLinear::Simd(w) => x.apply_op1_no_bwd(w.weights.as_ref()),
        }
    }
}

/// Weights in one of the [`Format`]s (out × in, row-major blocks as stored in the GGUF) for this module's
/// kernels.
#[derive(Clone, Debug)]
pub(crate) struct SimdWeights {
    weights: Arc<QTensor>,
    format: Format,
    /// Rows of the weight matrix: output features.
    outputs: usize,
    /// Columns of the weight matrix: input features, a multiple of the format's block.
    inputs: usize,
}

/// Activation rows quantized to 8 bits per block as ggml's `quantize_row_q8_0`/`quantize_row_q8_1`
/// quantize them.
struct Activations {
    /// `rows × blocks × 32` values.
    qs: Vec<i8>,
    /// Block scales `f16(max|x| / 127)`, widened.
    d: Vec<f32>,
    /// Q8_1: `f16(d · Σq)` with the unrounded `d`, widened; Q8_0: empty.
    s: Vec<f32>,
    /// Blocks per row.
    blocks: usize,
}

impl Activations {
    /// Quantizes `x` (whole rows of `blocks · 32` values): Q8_1 when `with_sums`, else Q8_0.
    fn quantize(x: &[f32], blocks: usize, with_sums: bool) -> Self {
        let count = x.len() / BLOCK;
        let mut qs = vec![0i8; count * BLOCK];
        let mut d = vec![0f32; count];
        let mut s = if with_sums {
            vec![0f32; count]
        } else {
            Vec::new()
        };
        #[cfg(target_arch = "x86_64")]
        if simd_available() {
            // SAFETY: the features were detected.
            unsafe { avx2::quantize(x, &mut qs, &mut d, &mut s, with_sums) };
            return Activations { qs, d, s, blocks };
        }
        quantize_blocks(x, &mut qs, &mut d, &mut s, with_sums);
        Activations { qs, d, s, blocks }
    }
}

/// The blocks of [`Activations::quantize`], into `qs`, `d` and (with sums) `s`.
#[inline(always)]
fn quantize_blocks(x: &[f32], qs: &mut [i8], d: &mut [f32], s: &mut [f32], with_sums: bool) {
    for (b, values) in x.chunks_exact(BLOCK).enumerate() {
        let amax = values.iter().fold(0f32, |m, v| m.max(v.abs()));
        let scale = amax / 127.0;
        let multiplier = if amax != 0.0 { 127.0 / amax } else { 0.0 };
        let mut sum = 0i32;
        for (q, &v) in qs[b * BLOCK..(b + 1) * BLOCK].iter_mut().zip(values) {
            // |v · multiplier| <= 127 (plus rounding), so the cast keeps the value.
            *q = (v * multiplier).round_ties_even() as i8;
            sum += i32::from(*q);
        }
        d[b] = f16::from_f32(scale).to_f32();
        if with_sums {
            s[b] = f16::from_f32(scale * sum as f32).to_f32();
        }
    }
}

impl SimdWeights {
    /// `rows` rows of output (`outputs` wide) for `rows` activation rows, into `out`.
    fn product(&self, x: &[f32], rows: usize, out: &mut [f32]) -> Result<()> {
        let blocks = self.inputs / self.format.block_values();
        let data = self.weights.data()?;
        let bytes: &[u8] = &data;
        let row_bytes = blocks * self.format.block_bytes();
        if bytes.len() < self.outputs * row_bytes {
            candle_core::bail!(
                "quantized weights hold {} bytes, {} expected",
                bytes.len(),
                self.outputs * row_bytes
            );
        }
        let weight_row = |col: usize| &bytes[col * row_bytes..(col + 1) * row_bytes];
        match self.format {
            Format::Blocks(format) => {
                let acts = Activations::quantize(x, blocks, format.with_sums());
                for_each_output(
                    self.outputs,
                    rows,
                    out,
                    |col, row| {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: `simd_available()` held when these weights were built (AVX2, FMA,
                        // F16C); the weight rows `col..col + 4` and the activation row exist (checked
                        // above).
                        let values =
                            unsafe { avx2::columns4(format, bytes, row_bytes, col, &acts, row) };
                        #[cfg(not(target_arch = "x86_64"))]
                        let values = std::array::from_fn(|c| {
                            reference_dot(format, weight_row(col + c), &acts, row)
                        });
                        values
                    },
                    |col, row| reference_dot(format, weight_row(col), &acts, row),
                );
            }
            Format::K(format) => {
                let acts = k_quants::quantize(x, blocks, format);
                for_each_output(
                    self.outputs,
                    rows,
                    out,
                    |col, row| {
                        std::array::from_fn(|c| {
                            #[cfg(target_arch = "x86_64")]
                            // SAFETY: `simd_available()` held when these weights were built.
                            let value = unsafe {
                                k_quants::avx2::dot(format, weight_row(col + c), &acts, row)
                            };
                            #[cfg(not(target_arch = "x86_64"))]
                            let value =
                                k_quants::reference_dot(format, weight_row(col + c), &acts, row);
                            value
                        })
                    },
                    |col, row| k_quants::reference_dot(format, weight_row(col), &acts, row),
                );
            }
        }
        Ok(())
    }
}

/// Fills `out` (`rows` rows of `outputs` values): groups of four columns on candle's CPU thread pool with
/// `group(col, row)` (values `col..col + 4` of row `row`), the columns past the last group with
/// `single(col, row)`.
fn for_each_output(
    outputs: usize,
    rows: usize,
    out: &mut [f32],
    group: impl Fn(usize, usize) -> [f32; COLUMNS] + Sync,
    single: impl Fn(usize, usize) -> f32,
) {
    assert!(out.len() >= rows * outputs);
    let groups = outputs / COLUMNS;
    let out_addr = out.as_mut_ptr() as usize;
    let work = |g: usize| {
        let col = g * COLUMNS;
        for row in 0..rows {
            let values = group(col, row);
            // SAFETY: each (row, column) of `out` is written by exactly one work item (columns
            // `col..col + 4` belong to group `g` alone), and `out` holds `rows · outputs` values.
            unsafe {
                let dst = (out_addr as *mut f32).add(row * outputs + col);
                std::ptr::copy_nonoverlapping(values.as_ptr(), dst, COLUMNS);
            }
        }
    };
    candle_core::utils::barrier_pool().execute_chunked(groups, |range| range.for_each(work));
    for col in groups * COLUMNS..outputs {
        for row in 0..rows {
            out[row * outputs + col] = single(col, row);
        }
    }
}

impl CustomOp1 for SimdWeights {
    fn name(&self) -> &'static str {
        "ambres-qmatmul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("input tensor is not contiguous {layout:?}")
        };
        let dims = layout.shape().dims();
        let Some((&inputs, lead)) = dims.split_last() else {
            candle_core::bail!("input tensor has no dimension {layout:?}")
        };
        if inputs != self.inputs || lead.is_empty() {
            candle_core::bail!(
                "input tensor {layout:?} incompatible with weights ({}, {})",
                self.outputs,
                self.inputs
            )
        }
        let x = match storage {
            CpuStorage::F32(values) => &values[start..end],
            _ => candle_core::bail!("expected f32 input (other types go to candle's product)"),
        };
        let rows = x.len() / inputs;
        let mut out = vec![0f32; rows * self.outputs];
        self.product(x, rows, &mut out)?;
        let mut shape = lead.to_vec();
        shape.push(self.outputs);
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }
}

/// The 32 values of a weight block as integers (the scale aside): Q4_1's nibbles (the offset `m` aside),
/// Q5_0's five-bit values minus 16, Q8_0's bytes.
fn block_values(format: BlockFormat, block: &[u8]) -> [i32; BLOCK] {
    let half = BLOCK / 2;
    match format {
        BlockFormat::Q4_1 => std::array::from_fn(|i| {
            let byte = block[4 + i % half];
            i32::from(if i < half { byte & 0x0F } else { byte >> 4 })
        }),
        BlockFormat::Q5_0 => {
            let qh = u32::from_le_bytes([block[2], block[3], block[4], block[5]]);
            std::array::from_fn(|i| {
                let byte = block[6 + i % half];
                let nibble = if i < half { byte & 0x0F } else { byte >> 4 };
                (i32::from(nibble) | (((qh >> i) & 1) << 4) as i32) - 16
            })
        }
        BlockFormat::Q8_0 => std::array::from_fn(|i| i32::from(block[2 + i] as i8)),
    }
}

/// One output value in the arithmetic of ggml's AVX2 products, without SIMD: weight row `weights` (its
/// blocks from the start) with activation row `row`. Eight f32 lanes, lane `k` accumulating
/// `fma(d_w · d_x, Σ elements 4k..4k + 4, lane)` block after block; the lanes summed as ggml's
/// `hsum_float_8` sums them; for Q4_1 plus `Σ fma(m_w, s_x)`, accumulated on its own.
fn reference_dot(format: BlockFormat, weights: &[u8], acts: &Activations, row: usize) -> f32 {
    let bb = format.block_bytes();
    let half = |b: &[u8]| f16::from_le_bytes([b[0], b[1]]).to_f32();
    let mut lanes = [0f32; LANES];
    let mut offsets = 0f32;
    for b in 0..acts.blocks {
        let block = &weights[b * bb..(b + 1) * bb];
        let a = row * acts.blocks + b;
        let y = &acts.qs[a * BLOCK..(a + 1) * BLOCK];
        let w = block_values(format, block);
        let scale = half(&block[0..2]) * acts.d[a];
        for (k, lane) in lanes.iter_mut().enumerate() {
            let dot: i32 = (4 * k..4 * k + 4).map(|i| w[i] * i32::from(y[i])).sum();
            *lane = scale.mul_add(dot as f32, *lane);
        }
        if format == BlockFormat::Q4_1 {
            offsets = half(&block[2..4]).mul_add(acts.s[a], offsets);
        }
    }
    let sum = hsum_lanes(lanes);
    match format {
        BlockFormat::Q4_1 => sum + offsets,
        BlockFormat::Q5_0 | BlockFormat::Q8_0 => sum,
    }
}

/// The sum of eight f32 lanes in the order of ggml's `hsum_float_8`: `(l_k + l_{k+4})`, then pairs.
fn hsum_lanes(lanes: [f32; LANES]) -> f32 {
    let quads: [f32; 4] = std::array::from_fn(|k| lanes[k + 4] + lanes[k]);
    (quads[0] + quads[2]) + (quads[1] + quads[3])
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use std::arch::x86_64::*;

    use super::{Activations, BLOCK, BlockFormat, COLUMNS};

    /// The 32 four-bit values of a block's `qs` as bytes, in element order (low nibbles are elements
    /// 0–15, high nibbles 16–31).
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn nibbles(qs: *const u8) -> __m256i {
        // SAFETY: the caller passes 16 readable bytes.
        let q = unsafe { _mm_lddqu_si128(qs.cast()) };
        let high = _mm_srli_epi16::<4>(q);
        _mm256_and_si256(_mm256_set_m128i(high, q), _mm256_set1_epi8(0x0F))
    }

    /// Q5_0's fifth bits (`qh`, bit i for element i) as bytes 0x10 or 0.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn fifth_bits(qh: *const u8) -> __m256i {
        // SAFETY: the caller passes 16 readable bytes (the four of `qh` and the block after them).
        let bits = unsafe { _mm_lddqu_si128(qh.cast()) };
        let spread = _mm256_shuffle_epi8(
            _mm256_broadcastd_epi32(bits),
            _mm256_setr_epi8(
                0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3,
                3, 3, 3, 3,
            ),
        );
        let select = _mm256_set1_epi64x(0x8040_2010_0804_0201_u64 as i64);
        let set = _mm256_cmpeq_epi8(_mm256_and_si256(spread, select), select);
        _mm256_and_si256(set, _mm256_set1_epi8(0x10))
    }

    /// The sum of the eight lanes, in ggml's `hsum_float_8` order.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) unsafe fn hsum(x: __m256) -> f32 {
        let r = _mm_add_ps(_mm256_extractf128_ps::<1>(x), _mm256_castps256_ps128(x));
        let r = _mm_add_ps(r, _mm_movehl_ps(r, r));
        _mm_cvtss_f32(_mm_add_ss(r, _mm_movehdup_ps(r)))
    }

    /// Output values `col..col + 4` (weight rows) for activation row `row`, as [`super::reference_dot`]
    /// computes each.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C; `weights` holds rows `col..col + 4` of `row_bytes` each; `acts`
    /// holds row `row`.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn columns4(
        format: BlockFormat,
        weights: &[u8],
        row_bytes: usize,
        col: usize,
        acts: &Activations,
        row: usize,
    ) -> [f32; COLUMNS] {
        assert!(weights.len() >= (col + COLUMNS) * row_bytes);
        assert!(row_bytes >= acts.blocks * format.block_bytes());
        assert!(acts.d.len() >= (row + 1) * acts.blocks);
        assert!(!format.with_sums() || acts.s.len() >= (row + 1) * acts.blocks);
        // SAFETY: the rows and the activation row exist (asserted above); the features are the caller's.
        unsafe {
            let weights = weights.as_ptr().add(col * row_bytes);
            match format {
                BlockFormat::Q4_1 => columns4_of::<Q4_1>(weights, row_bytes, acts, row),
                BlockFormat::Q5_0 => columns4_of::<Q5_0>(weights, row_bytes, acts, row),
                // One row after the other: the output layers (Gemma 3's 262,144 rows) stream their
                // weights, and one row at a time reads them in order.
                BlockFormat::Q8_0 => std::array::from_fn(|c| {
                    q8_0_row(weights.wrapping_add(c * row_bytes), acts, row)
                }),
            }
        }
    }

    /// [`BlockFormat`] as a constant, so that each format's loop is compiled on its own.
    const Q4_1: u8 = 0;
    const Q5_0: u8 = 1;

    /// [`columns4`] for Q4_1 or Q5_0, from the first block of the first of the four weight rows.
    ///
    /// # Safety
    /// As [`columns4`], with `weights` at row `col`.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn columns4_of<const F: u8>(
        weights: *const u8,
        row_bytes: usize,
        acts: &Activations,
        row: usize,
    ) -> [f32; COLUMNS] {
        let bb = if F == Q4_1 { 20 } else { 22 };
        // Pointers advanced with `wrapping_add` and no checked arithmetic in the loop: the tests run this
        // crate optimised but with debug assertions, which would otherwise check every step.
        let first = row * acts.blocks;
        let mut ys = acts.qs.as_ptr().wrapping_add(first * BLOCK);
        let mut dys = acts.d.as_ptr().wrapping_add(first);
        let mut sys = if F == Q4_1 {
            acts.s.as_ptr().wrapping_add(first)
        } else {
            std::ptr::null()
        };
        let mut rows: [*const u8; COLUMNS] =
            std::array::from_fn(|c| weights.wrapping_add(c * row_bytes));
        let ones16 = _mm256_set1_epi16(1);
        let ones8 = _mm256_set1_epi8(1);
        // Per 32-bit word (the first four bytes of a block): its first f16, then its second.
        let split = _mm_setr_epi8(0, 1, 4, 5, 8, 9, 12, 13, 2, 3, 6, 7, 10, 11, 14, 15);
        let mut acc = [_mm256_setzero_ps(); COLUMNS];
        let mut offsets = _mm_setzero_ps();
        for _ in 0..acts.blocks {
            // SAFETY (all loads): the current block of the four rows and the current activation block
            // exist (asserted by `columns4`).
            // (`lddqu` rather than `loadu`: std's `loadu` is a copy, checked on every call when debug
            // assertions are on, as in the tests.)
            let y = unsafe { _mm256_lddqu_si256(ys.cast()) };
            let dy = unsafe { _mm256_broadcast_ss(&*dys) };
            // Each row's block starts with 16 readable bytes (blocks are 20, 22 or 34 bytes).
            let head = |c: usize| unsafe { _mm_lddqu_si128(rows[c].cast()) };
            let words = _mm_unpacklo_epi64(
                _mm_unpacklo_epi32(head(0), head(1)),
                _mm_unpacklo_epi32(head(2), head(3)),
            );
            // The four blocks' d (lanes 0–3) and second f16 (4–7: Q4_1's m).
            let halves = _mm256_cvtph_ps(_mm_shuffle_epi8(words, split));
            let scales = _mm256_mul_ps(halves, dy);
            if F == Q4_1 {
                let sy = unsafe { _mm_broadcast_ss(&*sys) };
                offsets = _mm_fmadd_ps(_mm256_extractf128_ps::<1>(halves), sy, offsets);
            }
            // Q5_0: 16 · (the activations' sum per lane), to take the 16 off the weights exactly.
            let offset16 = if F == Q5_0 {
                _mm256_slli_epi32::<4>(_mm256_madd_epi16(_mm256_maddubs_epi16(ones8, y), ones16))
            } else {
                _mm256_setzero_si256()
            };
            let dot = |p: *const u8| -> __m256i {
                // Each lane: the exact dot product of four elements (pairs fit in i16: the weights are
                // at most 31, unsigned, against |y| <= 127).
                match F {
                    Q4_1 => unsafe {
                        _mm256_madd_epi16(
                            _mm256_maddubs_epi16(nibbles(p.wrapping_add(4)), y),
                            ones16,
                        )
                    },
                    _ => unsafe {
                        let w = _mm256_or_si256(
                            nibbles(p.wrapping_add(6)),
                            fifth_bits(p.wrapping_add(2)),
                        );
                        _mm256_sub_epi32(
                            _mm256_madd_epi16(_mm256_maddubs_epi16(w, y), ones16),
                            offset16,
                        )
                    },
                }
            };
            let (d0, d1, d2, d3) = (dot(rows[0]), dot(rows[1]), dot(rows[2]), dot(rows[3]));
            let lane = |i: i32| _mm256_permutevar8x32_ps(scales, _mm256_set1_epi32(i));
            acc[0] = _mm256_fmadd_ps(lane(0), _mm256_cvtepi32_ps(d0), acc[0]);
            acc[1] = _mm256_fmadd_ps(lane(1), _mm256_cvtepi32_ps(d1), acc[1]);
            acc[2] = _mm256_fmadd_ps(lane(2), _mm256_cvtepi32_ps(d2), acc[2]);
            acc[3] = _mm256_fmadd_ps(lane(3), _mm256_cvtepi32_ps(d3), acc[3]);
            for r in &mut rows {
                *r = r.wrapping_add(bb);
            }
            ys = ys.wrapping_add(BLOCK);
            dys = dys.wrapping_add(1);
            if F == Q4_1 {
                sys = sys.wrapping_add(1);
            }
        }
        let mut out = acc.map(|lanes| unsafe { hsum(lanes) });
        if F == Q4_1 {
            let mut extra = [0f32; COLUMNS];
            // SAFETY: `extra` holds four f32.
            unsafe { _mm_storeu_ps(extra.as_mut_ptr(), offsets) };
            for (value, extra) in out.iter_mut().zip(extra) {
                *value += extra;
            }
        }
        out
    }

    /// One Q8_0 output (weight row `weights`) for activation row `row`, in the same arithmetic as
    /// [`columns4_of`].
    ///
    /// # Safety
    /// As [`columns4`], with `weights` at the row.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn q8_0_row(weights: *const u8, acts: &Activations, row: usize) -> f32 {
        let first = row * acts.blocks;
        let mut ys = acts.qs.as_ptr().wrapping_add(first * BLOCK);
        let mut dys = acts.d.as_ptr().wrapping_add(first);
        let mut block = weights;
        let ones16 = _mm256_set1_epi16(1);
        let mut acc = _mm256_setzero_ps();
        for _ in 0..acts.blocks {
            // SAFETY: the block and the activation block exist (asserted by `columns4`).
            unsafe {
                let y = _mm256_lddqu_si256(ys.cast());
                let w = _mm256_lddqu_si256(block.wrapping_add(2).cast());
                let dw = _mm_cvtph_ps(_mm_lddqu_si128(block.cast()));
                let scale = _mm256_broadcastss_ps(_mm_mul_ss(dw, _mm_load_ss(dys)));
                let products = _mm256_maddubs_epi16(_mm256_sign_epi8(w, w), _mm256_sign_epi8(y, w));
                let dot = _mm256_madd_epi16(products, ones16);
                acc = _mm256_fmadd_ps(scale, _mm256_cvtepi32_ps(dot), acc);
            }
            block = block.wrapping_add(34);
            ys = ys.wrapping_add(BLOCK);
            dys = dys.wrapping_add(1);
        }
        unsafe { hsum(acc) }
    }

    /// [`super::Activations::quantize`]'s block loop with AVX2 available (the rounding compiles to one
    /// instruction instead of a call).
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn quantize(
        x: &[f32],
        qs: &mut [i8],
        d: &mut [f32],
        s: &mut [f32],
        with_sums: bool,
    ) {
        super::quantize_blocks(x, qs, d, s, with_sums);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Seeded values in about [-2, 2] (a small linear congruential generator).
    pub(super) fn values(n: usize, seed: u64) -> Vec<f32> {
        crate::test_util::scaled_values(n, seed, 2.0)
    }

    /// Activations with the edge cases of the 8-bit rounding: a zero block, a block of one large value,
    /// and a block whose values land exactly halfway between two integers (max 127: multiplier 1).
    pub(super) fn activations(rows: usize, inputs: usize) -> Vec<f32> {
        let mut x = values(rows * inputs, 11);
        x[..BLOCK].fill(0.0);
        if x.len() >= 3 * BLOCK {
            x[BLOCK] = 1e4;
            let ties = &mut x[2 * BLOCK..3 * BLOCK];
            for (i, v) in ties.iter_mut().enumerate() {
                *v = (i as f32 - 16.0) + 0.5;
            }
            ties[0] = 127.0;
        }
        x
    }

    /// ggml's own functions for a weight format, from the llama.cpp build linked into the tests: its
    /// activation quantizer, the activations' block size and its dot product.
    pub(super) struct Ggml {
        pub(super) quantize: unsafe extern "C" fn(*const f32, *mut std::ffi::c_void, i64),
        pub(super) act_block_bytes: usize,
        pub(super) dot: unsafe extern "C" fn(
            std::ffi::c_int,
            *mut f32,
            usize,
            *const std::ffi::c_void,
            usize,
            *const std::ffi::c_void,
            usize,
            std::ffi::c_int,
        ),
    }

    impl Ggml {
        pub(super) fn of(format: Format) -> Self {
            use llama_cpp_sys_2 as sys;
            let (weight, acts, act_block_bytes) = match format {
                Format::Blocks(BlockFormat::Q4_1) => (sys::GGML_TYPE_Q4_1, sys::GGML_TYPE_Q8_1, 36),
                Format::Blocks(BlockFormat::Q5_0) => (sys::GGML_TYPE_Q5_0, sys::GGML_TYPE_Q8_0, 34),
                Format::Blocks(BlockFormat::Q8_0) => (sys::GGML_TYPE_Q8_0, sys::GGML_TYPE_Q8_0, 34),
                // block_q8_K: d: f32, qs: [i8; 256], bsums: [i16; 16].
                Format::K(k_quants::KFormat::Q4K) => {
                    (sys::GGML_TYPE_Q4_K, sys::GGML_TYPE_Q8_K, 292)
                }
                Format::K(k_quants::KFormat::Q6K) => {
                    (sys::GGML_TYPE_Q6_K, sys::GGML_TYPE_Q8_K, 292)
                }
            };
            // SAFETY: `ggml_cpu_init` may be called more than once; the traits are static tables.
            unsafe {
                sys::ggml_cpu_init();
                let weight = &*sys::ggml_get_type_traits_cpu(weight);
                assert_eq!(
                    weight.vec_dot_type, acts,
                    "{format:?}: ggml pairs it with another format"
                );
                let acts = &*sys::ggml_get_type_traits_cpu(acts);
                Ggml {
                    quantize: acts.from_float.expect("ggml quantizes activations"),
                    act_block_bytes,
                    dot: weight.vec_dot.expect("ggml has the product"),
                }
            }
        }

        /// Whether ggml was built with the instructions whose arithmetic this module follows.
        pub(super) fn follows_avx2() -> bool {
            use llama_cpp_sys_2 as sys;
            // SAFETY: plain queries of ggml's build.
            unsafe {
                sys::ggml_cpu_has_avx2() != 0
                    && sys::ggml_cpu_has_fma() != 0
                    && sys::ggml_cpu_has_f16c() != 0
            }
        }
    }

    /// Our product and ggml's on the same weights (quantized by candle, in GGUF's layout) and
    /// activations: the quantized activations and every output equal bit for bit.
    /// The 32-value block format of `dtype`.
    fn block_format(dtype: GgmlDType) -> BlockFormat {
        match Format::of(dtype, 8) {
            Some(Format::Blocks(format)) => format,
            other => panic!("{dtype:?} is {other:?}"),
        }
    }

    fn compare_with_ggml(dtype: GgmlDType, outputs: usize, inputs: usize, rows: usize) {
        let format = block_format(dtype);
        let device = Device::Cpu;
        let w = Tensor::from_vec(values(outputs * inputs, 7), (outputs, inputs), &device).unwrap();
        let q = QTensor::quantize(&w, dtype).unwrap();
        let bytes = q.data().unwrap().to_vec();
        let row_bytes = inputs / BLOCK * format.block_bytes();
        let ours = QLinear::from_qtensor(q).unwrap();
        assert!(
            matches!(ours, QLinear::Simd(_)),
            "{dtype:?} uses our kernel"
        );
        let x = activations(rows, inputs);
        let ggml = Ggml::of(Format::Blocks(format));
        let blocks = inputs / BLOCK;
        let mut acts = vec![0u8; rows * blocks * ggml.act_block_bytes];
        // SAFETY: `acts` holds the quantized blocks of all rows.
        unsafe { (ggml.quantize)(x.as_ptr(), acts.as_mut_ptr().cast(), x.len() as i64) };
        let mine = Activations::quantize(&x, blocks, format.with_sums());
        let f16_bits = |b: &[u8]| u16::from_le_bytes([b[0], b[1]]);
        for (i, block) in acts.chunks_exact(ggml.act_block_bytes).enumerate() {
            assert_eq!(
                f16_bits(block),
                f16::from_f32(mine.d[i]).to_bits(),
                "d of block {i}"
            );
            if format.with_sums() {
                assert_eq!(
                    f16_bits(&block[2..]),
                    f16::from_f32(mine.s[i]).to_bits(),
                    "s {i}"
                );
            }
            let qs = &block[ggml.act_block_bytes - BLOCK..];
            let expected: Vec<i8> = qs.iter().map(|&b| b as i8).collect();
            assert_eq!(
                &mine.qs[i * BLOCK..(i + 1) * BLOCK],
                &expected[..],
                "qs of block {i}"
            );
        }
        let x = Tensor::from_vec(x, (rows, inputs), &device).unwrap();
        let got = ours.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        for (r, got) in got.iter().enumerate() {
            for (o, value) in got.iter().enumerate() {
                let mut expected = 0f32;
                // SAFETY: weight row `o` and activation row `r` lie inside their buffers.
                unsafe {
                    (ggml.dot)(
                        inputs as i32,
                        &mut expected,
                        0,
                        bytes.as_ptr().add(o * row_bytes).cast(),
                        0,
                        acts.as_ptr().add(r * blocks * ggml.act_block_bytes).cast(),
                        0,
                        1,
                    );
                }
                assert_eq!(
                    value.to_bits(),
                    expected.to_bits(),
                    "{dtype:?} {outputs}x{inputs}, row {r}, output {o}: ours {value}, ggml {expected}"
                );
            }
        }
    }

    const SHAPES: [(usize, usize, usize); 4] =
        [(192, 576, 1), (64, 96, 3), (13, 128, 2), (5, 64, 1)];

    #[test]
    fn products_and_activations_equal_ggmls_bit_for_bit() {
        if !simd_available() {
            // Our products run the scalar reference here (tested on its own below), and ggml's
            // AVX2 functions cannot run on this CPU either.
            eprintln!("skipped: this CPU has no AVX2, FMA and F16C");
            return;
        }
        // The CPU runs our AVX2 products: a llama.cpp build without them would compare nothing, which
        // must not pass as a comparison.
        assert!(
            Ggml::follows_avx2(),
            "this CPU has AVX2, FMA and F16C but the linked llama.cpp build does not use them: \
             build llama.cpp for this CPU (GGML_NATIVE) to compare the products with ggml's"
        );
        for dtype in [GgmlDType::Q4_1, GgmlDType::Q5_0, GgmlDType::Q8_0] {
            for (outputs, inputs, rows) in SHAPES {
                compare_with_ggml(dtype, outputs, inputs, rows);
            }
            // Gemma 3 270M's feed-forward width and SmolLM2's.
            compare_with_ggml(dtype, 8, 2048, 1);
            compare_with_ggml(dtype, 8, 1536, 2);
        }
    }

    /// The scalar reference, written from ggml's arithmetic, on every output of our product.
    #[test]
    fn products_equal_the_scalar_reference_bit_for_bit() {
        for dtype in [GgmlDType::Q4_1, GgmlDType::Q5_0, GgmlDType::Q8_0] {
            let format = block_format(dtype);
            for (outputs, inputs, rows) in SHAPES {
                let w =
                    Tensor::from_vec(values(outputs * inputs, 3), (outputs, inputs), &Device::Cpu)
                        .unwrap();
                let q = QTensor::quantize(&w, dtype).unwrap();
                let bytes = q.data().unwrap().to_vec();
                let layer = QLinear::from_qtensor(q).unwrap();
                let x = activations(rows, inputs);
                let acts = Activations::quantize(&x, inputs / BLOCK, format.with_sums());
                let got = layer
                    .forward(&Tensor::from_vec(x, (rows, inputs), &Device::Cpu).unwrap())
                    .unwrap()
                    .to_vec2::<f32>()
                    .unwrap();
                let row_bytes = inputs / BLOCK * format.block_bytes();
                for (r, got) in got.iter().enumerate() {
                    for (o, value) in got.iter().enumerate() {
                        let weights = &bytes[o * row_bytes..(o + 1) * row_bytes];
                        let expected = reference_dot(format, weights, &acts, r);
                        assert_eq!(
                            value.to_bits(),
                            expected.to_bits(),
                            "{dtype:?} row {r} output {o}"
                        );
                    }
                }
            }
        }
    }

    /// The 8-bit rounding itself: ties go to the even integer (candle rounds them away from zero), the
    /// multiplier is 127 / max, a zero block is all zeros, Q8_1's s is d · Σq with the unrounded d.
    #[test]
    fn activations_round_as_ggml_does() {
        let mut x = vec![0f32; 2 * BLOCK];
        x[0] = 127.0;
        x[1] = 2.5;
        x[2] = -3.5;
        x[3] = 0.5;
        x[4] = -0.5;
        let acts = Activations::quantize(&x, 2, true);
        assert_eq!(&acts.qs[..5], &[127, 2, -4, 0, 0]);
        assert_eq!(acts.d[0], f16::from_f32(1.0).to_f32());
        assert_eq!(acts.s[0], f16::from_f32(125.0).to_f32());
        assert!(acts.qs[BLOCK..].iter().all(|&q| q == 0));
        assert_eq!((acts.d[1], acts.s[1]), (0.0, 0.0));
        let q8_0 = Activations::quantize(&x, 2, false);
        assert_eq!(q8_0.qs, acts.qs);
        assert!(q8_0.s.is_empty());
    }

    /// Against candle's `QMatMul` on the same weights: the two round activations to 8 bits differently
    /// (ties, the multiplier) and sum in another order, so they agree within a bound, not bit for bit.
    #[test]
    fn products_agree_with_candles_within_the_8_bit_rounding() {
        for dtype in [GgmlDType::Q4_1, GgmlDType::Q5_0, GgmlDType::Q8_0] {
            let (outputs, inputs, rows) = (96, 576, 2);
            let device = Device::Cpu;
            let w =
                Tensor::from_vec(values(outputs * inputs, 5), (outputs, inputs), &device).unwrap();
            let q = || QTensor::quantize(&w, dtype).unwrap();
            let x = Tensor::from_vec(values(rows * inputs, 13), (rows, inputs), &device).unwrap();
            let ours = QLinear::from_qtensor(q()).unwrap().forward(&x).unwrap();
            let theirs = QMatMul::from_qtensor(q()).unwrap().forward(&x).unwrap();
            let exact = x
                .matmul(&q().dequantize(&device).unwrap().t().unwrap())
                .unwrap();
            let [ours, theirs, exact] =
                [ours, theirs, exact].map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let largest = exact.iter().fold(0f32, |m, v| m.max(v.abs()));
            let mut worst = 0f32;
            for ((a, b), e) in ours.iter().zip(&theirs).zip(&exact) {
                worst = worst.max((a - b).abs());
                // Both are within the 8-bit rounding of the exact product of the quantized weights.
                assert!(
                    (a - e).abs() < 0.02 * largest,
                    "{dtype:?}: ours {a}, exact {e}"
                );
            }
            assert!(
                worst < 0.01 * largest,
                "{dtype:?}: ours and candle's differ by {worst}"
            );
        }
    }

    #[test]
    fn a_batch_gives_what_its_rows_give_one_by_one() {
        let device = Device::Cpu;
        let w = Tensor::from_vec(values(40 * 64, 3), (40, 64), &device).unwrap();
        let layer = QLinear::from_qtensor(QTensor::quantize(&w, GgmlDType::Q4_1).unwrap()).unwrap();
        let x = Tensor::from_vec(values(5 * 64, 5), (5, 64), &device).unwrap();
        let batch = layer.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        for (r, expected) in batch.iter().enumerate() {
            let one = layer.forward(&x.narrow(0, r, 1).unwrap()).unwrap();
            assert_eq!(&one.to_vec2::<f32>().unwrap()[0], expected, "row {r}");
        }
    }

    #[test]
    fn other_formats_use_candles_product() {
        // Q5_K, and Q4_K with a row count llama.cpp does not repack (30).
        for (dtype, rows) in [(GgmlDType::Q5K, 32), (GgmlDType::Q4K, 30)] {
            let w = Tensor::from_vec(values(256 * rows, 1), (rows, 256), &Device::Cpu).unwrap();
            let layer = QLinear::from_qtensor(QTensor::quantize(&w, dtype).unwrap()).unwrap();
            assert!(matches!(layer, QLinear::Candle(_)), "{dtype:?} x {rows}");
        }
    }

    #[test]
    fn a_wrong_input_width_is_an_error_and_f16_input_goes_to_candle() {
        let w = Tensor::from_vec(values(16 * 64, 2), (16, 64), &Device::Cpu).unwrap();
        let q = || QTensor::quantize(&w, GgmlDType::Q4_1).unwrap();
        let layer = QLinear::from_qtensor(q()).unwrap();
        let narrow = Tensor::zeros((1, 32), DType::F32, &Device::Cpu).unwrap();
        assert!(layer.forward(&narrow).is_err());
        let x = Tensor::from_vec(values(64, 9), (1, 64), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F16)
            .unwrap();
        let ours = layer.forward(&x).unwrap().to_dtype(DType::F32).unwrap();
        let theirs = QMatMul::from_qtensor(q()).unwrap().forward(&x).unwrap();
        let theirs = theirs.to_dtype(DType::F32).unwrap();
        assert_eq!(
            ours.to_vec2::<f32>().unwrap(),
            theirs.to_vec2::<f32>().unwrap()
        );
    }
}
