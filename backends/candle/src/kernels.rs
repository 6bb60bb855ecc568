//! Quantized matrix products for the two GGUF formats that candle 0.11.1 multiplies with scalar code on
//! x86: Q4_1 (every layer of SmolLM2-135M Q4_1) and Q5_0 (the query, key and feed-forward gate/up weights
//! of Gemma 3 270M Q4_K_M). candle has AVX2 kernels for Q4_0, Q8_0 and the K-quants, not for these two;
//! profiling SmolLM2 through candle put most of a decoding step in `BlockQ4_1::vec_dot_unopt`.
//!
//! [`QLinear`] computes `x · Wᵀ` as candle's `QMatMul` does, bit for bit: each activation row is
//! quantized to 8 bits per 32-value block (Q8_1 for Q4_1 weights, Q8_0 for Q5_0) with candle's rounding,
//! each block's integer dot product is exact whatever the instructions, and the float part runs one output
//! column per vector lane, block after block, with the same multiplications and additions in the same order
//! (no fused multiply-add). Rows are computed independently, so a batch gives what the rows give one by
//! one. The unit tests compare against candle's product on random weights.
//!
//! Used when the CPU has AVX2 and F16C (checked at run time, no `target-cpu` flag needed); other formats,
//! other CPUs and GPU devices use candle's `QMatMul`. Work is split over candle's CPU thread pool (the
//! threads candle uses for its own products), eight output columns at a time.

use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Module, Result, Shape, Tensor};
use half::f16;

/// Values per quantization block (Q4_1, Q5_0, Q8_0, Q8_1).
const BLOCK: usize = 32;
/// Output columns one work item computes (one per lane of an AVX register of f32).
const COLUMNS: usize = 8;

/// The weight formats [`QLinear`] computes itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    /// `d: f16, m: f16, qs: [u8; 16]`: value = d · nibble + m.
    Q4_1,
    /// `d: f16, qh: [u8; 4], qs: [u8; 16]`: value = d · (nibble | fifth bit << 4 − 16).
    Q5_0,
    /// `d: f16, qs: [i8; 32]`: value = d · q. candle has an AVX2 product for it, but one that converts
    /// both scales through a function call per block; this module computes the same per-column
    /// vector arithmetic with the conversion inlined (Gemma 3's 262,144-row output layer, the SmolLM2 one).
    Q8_0,
}

impl Format {
    fn of(dtype: GgmlDType) -> Option<Self> {
        match dtype {
            GgmlDType::Q4_1 => Some(Format::Q4_1),
            GgmlDType::Q5_0 => Some(Format::Q5_0),
            GgmlDType::Q8_0 if q8_0_available() => Some(Format::Q8_0),
            _ => None,
        }
    }

    /// Bytes of one block.
    fn block_bytes(self) -> usize {
        match self {
            Format::Q4_1 => 20,
            Format::Q5_0 => 22,
            Format::Q8_0 => 34,
        }
    }
}

/// Whether this CPU runs the kernels of this module (AVX2 and F16C, detected once).
fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVAILABLE.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("f16c")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether Q8_0 runs here: candle's product for it is the per-column AVX2 one this module reproduces
/// only on CPUs with AVX2 and FMA and without AVX-VNNI or AVX-512 VNNI (where candle repacks Q8_0
/// into tiles and computes it another way, which this module leaves to candle). Read from CPUID, so
/// a CPU that reports VNNI is left to candle even where the OS disabled it.
fn q8_0_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVAILABLE.get_or_init(|| {
            use std::arch::x86_64::__cpuid_count;
            if !simd_available() || !std::arch::is_x86_feature_detected!("fma") {
                return false;
            }
            let leaf7 = __cpuid_count(7, 0);
            let avx512_vnni = leaf7.ecx & (1 << 11) != 0;
            let avx_vnni = leaf7.eax >= 1 && __cpuid_count(7, 1).eax & (1 << 4) != 0;
            !avx512_vnni && !avx_vnni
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
    /// candle's product (formats with a SIMD kernel in candle, other CPUs, GPU devices).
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
        if let Some(format) = Format::of(weights.dtype())
            && matches!(weights.device(), Device::Cpu)
            && simd_available()
        {
            let (rows, columns) = weights.shape().dims2()?;
            if columns.is_multiple_of(BLOCK) && columns > 0 && rows > 0 {
                return Ok(QLinear::Simd(SimdWeights {
                    weights,
                    format,
                    outputs: rows,
                    inputs: columns,
                }));
            }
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

/// Q4_1 or Q5_0 weights (out × in, row-major blocks as stored in the GGUF) for this module's kernels.
#[derive(Clone, Debug)]
pub(crate) struct SimdWeights {
    weights: Arc<QTensor>,
    format: Format,
    /// Rows of the weight matrix: output features.
    outputs: usize,
    /// Columns of the weight matrix: input features, a multiple of [`BLOCK`].
    inputs: usize,
}

/// Activation rows quantized to 8 bits per block, as candle quantizes them for the weight format.
struct Activations {
    /// `rows × blocks × 32` values.
    qs: Vec<i8>,
    /// Block scales (an f16 widened).
    d: Vec<f32>,
    /// Q8_1: the block's `d · Σq` as candle stores it (an f16 widened); Q8_0: unused (0).
    s: Vec<f32>,
    /// The block's `Σq` (used by the Q5_0 kernel).
    sums: Vec<i32>,
    blocks: usize,
}

impl Activations {
    /// Quantizes `rows` rows of `x` (each `blocks · 32` long): Q8_1 when `with_s`, else Q8_0. Both follow
    /// candle's `from_float`: `d = max|x| / 127` rounded to f16, `q = round(x / d)` with the reciprocal
    /// of the unrounded `d`; Q8_1's `s` is `f16(Σq) · f16(d)` in f16 arithmetic.
    fn quantize(x: &[f32], rows: usize, blocks: usize, with_s: bool) -> Self {
        let mut qs = vec![0i8; rows * blocks * BLOCK];
        let mut d = vec![0f32; rows * blocks];
        let mut s = vec![0f32; rows * blocks];
        let mut sums = vec![0i32; rows * blocks];
        for (b, values) in x.chunks_exact(BLOCK).enumerate() {
            let amax = values.iter().fold(0f32, |m, v| m.max(v.abs()));
            let scale = amax / 127.0;
            let inverse = if scale != 0.0 { 1.0 / scale } else { 0.0 };
            let scale16 = f16::from_f32(scale);
            let mut sum = 0i32;
            for (q, &v) in qs[b * BLOCK..(b + 1) * BLOCK].iter_mut().zip(values) {
                *q = (v * inverse).round() as i8;
                sum += i32::from(*q);
            }
            d[b] = scale16.to_f32();
            sums[b] = sum;
            if with_s {
                s[b] = (f16::from_f32(sum as f32) * scale16).to_f32();
            }
        }
        Activations {
            qs,
            d,
            s,
            sums,
            blocks,
        }
    }
}

impl SimdWeights {
    /// `rows` rows of output (`outputs` wide) for `rows` activation rows, into `out`.
    fn product(&self, x: &[f32], rows: usize, out: &mut [f32]) -> Result<()> {
        let blocks = self.inputs / BLOCK;
        let acts = Activations::quantize(x, rows, blocks, self.format == Format::Q4_1);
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
        let n = self.outputs;
        let groups = n / COLUMNS;
        let out_addr = out.as_mut_ptr() as usize;
        let format = self.format;
        let group = |g: usize| {
            let col = g * COLUMNS;
            for row in 0..rows {
                let mut sums = [0f32; COLUMNS];
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `simd_available()` held when these weights were built (AVX2 and F16C); the
                // weight rows `col..col + 8` and the activation row exist (checked above).
                unsafe {
                    avx2::columns8(format, bytes, row_bytes, col, &acts, row, &mut sums);
                }
                #[cfg(not(target_arch = "x86_64"))]
                for (c, sum) in sums.iter_mut().enumerate() {
                    *sum = scalar_dot(format, &bytes[(col + c) * row_bytes..], &acts, row);
                }
                // SAFETY: each (row, column) of `out` is written by exactly one work item (columns
                // `col..col + 8` belong to group `g` alone), and `out` holds `rows · n` values.
                unsafe {
                    let dst = (out_addr as *mut f32).add(row * n + col);
                    std::ptr::copy_nonoverlapping(sums.as_ptr(), dst, COLUMNS);
                }
            }
        };
        candle_core::utils::barrier_pool().execute_chunked(groups, |range| range.for_each(group));
        for col in groups * COLUMNS..n {
            for row in 0..rows {
                out[row * n + col] = match format {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as above; Q8_0 weights exist only where `q8_0_available()` held.
                    Format::Q8_0 => unsafe {
                        avx2::dot_q8_0(&bytes[col * row_bytes..], &acts, row)
                    },
                    _ => scalar_dot(format, &bytes[col * row_bytes..], &acts, row),
                };
            }
        }
        Ok(())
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

/// One output value without SIMD (the columns past the last group of eight), as candle computes it.
fn scalar_dot(format: Format, weights: &[u8], acts: &Activations, row: usize) -> f32 {
    let bb = format.block_bytes();
    let half = |b: &[u8]| f16::from_le_bytes([b[0], b[1]]).to_f32();
    let mut sum = 0f32;
    for b in 0..acts.blocks {
        let block = &weights[b * bb..(b + 1) * bb];
        let a = row * acts.blocks + b;
        let y = &acts.qs[a * BLOCK..(a + 1) * BLOCK];
        match format {
            Format::Q4_1 => {
                let qs = &block[4..20];
                let mut dot = 0i32;
                for j in 0..BLOCK / 2 {
                    dot += i32::from(qs[j] & 0x0F) * i32::from(y[j])
                        + i32::from(qs[j] >> 4) * i32::from(y[j + BLOCK / 2]);
                }
                sum += dot as f32 * half(&block[0..2]) * acts.d[a] + half(&block[2..4]) * acts.s[a];
            }
            Format::Q5_0 => {
                let qh = u32::from_le_bytes([block[2], block[3], block[4], block[5]]);
                let qs = &block[6..22];
                let mut dot = 0i32;
                for j in 0..BLOCK / 2 {
                    let low = i32::from(qs[j] & 0x0F) | (((qh >> j) & 1) << 4) as i32;
                    let high = i32::from(qs[j] >> 4) | (((qh >> (j + 16)) & 1) << 4) as i32;
                    dot += (low - 16) * i32::from(y[j]) + (high - 16) * i32::from(y[j + BLOCK / 2]);
                }
                sum += dot as f32 * half(&block[0..2]) * acts.d[a];
            }
            Format::Q8_0 => {
                // Not reached on x86 (`avx2::dot_q8_0` reproduces candle's vector order there).
                let dot: i32 = block[2..34]
                    .iter()
                    .zip(y)
                    .map(|(&w, &y)| i32::from(w as i8) * i32::from(y))
                    .sum();
                sum += dot as f32 * (half(&block[0..2]) * acts.d[a]);
            }
        }
    }
    sum
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Activations, BLOCK, COLUMNS, Format};

    /// The 32 four-bit values of a block's `qs` as bytes, in element order (low nibbles are elements
    /// 0–15, high nibbles 16–31).
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn nibbles(qs: *const u8) -> __m256i {
        // SAFETY: the caller passes 16 readable bytes.
        let q = unsafe { _mm_loadu_si128(qs.cast()) };
        let low = _mm_and_si128(q, _mm_set1_epi8(0x0F));
        let high = _mm_and_si128(_mm_srli_epi16::<4>(q), _mm_set1_epi8(0x0F));
        _mm256_set_m128i(high, low)
    }

    /// Q5_0's fifth bits (`qh`, bit i for element i) as bytes 0x10 or 0.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn fifth_bits(qh: *const u8) -> __m256i {
        // SAFETY: the caller passes 4 readable bytes.
        let bits = unsafe { std::ptr::read_unaligned(qh.cast::<i32>()) };
        let spread = _mm256_shuffle_epi8(
            _mm256_set1_epi32(bits),
            _mm256_setr_epi8(
                0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3,
                3, 3, 3, 3,
            ),
        );
        let select = _mm256_set1_epi64x(0x8040_2010_0804_0201_u64 as i64);
        let set = _mm256_cmpeq_epi8(_mm256_and_si256(spread, select), select);
        _mm256_and_si256(set, _mm256_set1_epi8(0x10))
    }

    /// Lane c of the result: the sum of the eight i32 lanes of `v[c]`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn lane_sums(v: &[__m256i; COLUMNS]) -> __m256i {
        let a = _mm256_hadd_epi32(_mm256_hadd_epi32(v[0], v[1]), _mm256_hadd_epi32(v[2], v[3]));
        let b = _mm256_hadd_epi32(_mm256_hadd_epi32(v[4], v[5]), _mm256_hadd_epi32(v[6], v[7]));
        _mm256_add_epi32(
            _mm256_permute2x128_si256::<0x20>(a, b),
            _mm256_permute2x128_si256::<0x31>(a, b),
        )
    }

    /// The two f16 at the start of block `b` in eight weight rows (`first` is row 0's block, `offsets`
    /// the rows' byte offsets from it), widened: Q4_1's (d, m); for Q5_0 the first is d (the second is
    /// half of `qh`, unused).
    #[inline]
    #[target_feature(enable = "avx2,f16c")]
    unsafe fn scales(first: *const u8, offsets: __m256i) -> (__m256, __m256) {
        // SAFETY: the caller passes four readable bytes at each offset.
        let words = unsafe { _mm256_i32gather_epi32::<1>(first.cast(), offsets) };
        // Per 128-bit lane: the four first halves, then the four second halves.
        let split = _mm256_shuffle_epi8(
            words,
            _mm256_setr_epi8(
                0, 1, 4, 5, 8, 9, 12, 13, 2, 3, 6, 7, 10, 11, 14, 15, 0, 1, 4, 5, 8, 9, 12, 13, 2,
                3, 6, 7, 10, 11, 14, 15,
            ),
        );
        // Quarters (first 0–3, second 0–3, first 4–7, second 4–7) to (first 0–7, second 0–7).
        let split = _mm256_permute4x64_epi64::<0xD8>(split);
        (
            _mm256_cvtph_ps(_mm256_castsi256_si128(split)),
            _mm256_cvtph_ps(_mm256_extracti128_si256::<1>(split)),
        )
    }

    /// `sums[c]` = the dot product of weight row `col + c` with activation row `row`, as candle's
    /// scalar `vec_dot` computes it.
    ///
    /// # Safety
    /// The CPU has AVX2 and F16C; `weights` holds rows `col..col + 8` of `row_bytes` each; `acts`
    /// holds row `row`.
    #[target_feature(enable = "avx2,f16c")]
    pub(super) unsafe fn columns8(
        format: Format,
        weights: &[u8],
        row_bytes: usize,
        col: usize,
        acts: &Activations,
        row: usize,
        sums: &mut [f32; COLUMNS],
    ) {
        let bb = format.block_bytes();
        assert!(weights.len() >= (col + COLUMNS) * row_bytes);
        if format == Format::Q8_0 {
            for (c, sum) in sums.iter_mut().enumerate() {
                // SAFETY: row `col + c` lies inside `weights` (asserted above).
                *sum = unsafe { dot_q8_0(&weights[(col + c) * row_bytes..], acts, row) };
            }
            return;
        }
        assert!(acts.d.len() >= (row + 1) * acts.blocks);
        let stride = i32::try_from(row_bytes).expect("a weight row under 256 MiB");
        assert!(stride.checked_mul(COLUMNS as i32).is_some());
        let offsets = _mm256_mullo_epi32(
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            _mm256_set1_epi32(stride),
        );
        let base = weights.as_ptr();
        let ones = _mm256_set1_epi16(1);
        let mut acc = _mm256_setzero_ps();
        for b in 0..acts.blocks {
            let a = row * acts.blocks + b;
            // SAFETY (all loads below): block `b` of rows `col..col + 8` lies inside `weights`, and
            // activation block `a` inside `acts.qs` (asserted above).
            let y = unsafe { _mm256_loadu_si256(acts.qs.as_ptr().add(a * BLOCK).cast()) };
            let first = unsafe { base.add(col * row_bytes + b * bb) };
            let mut products = [_mm256_setzero_si256(); COLUMNS];
            for (c, p) in products.iter_mut().enumerate() {
                let block = unsafe { first.add(c * row_bytes) };
                let w = match format {
                    Format::Q4_1 => unsafe { nibbles(block.add(4)) },
                    Format::Q5_0 => unsafe {
                        _mm256_or_si256(nibbles(block.add(6)), fifth_bits(block.add(2)))
                    },
                    Format::Q8_0 => unreachable!("Q8_0 returned above"),
                };
                // Unsigned weight bytes (at most 31) times signed activations: pairs fit in i16.
                *p = _mm256_madd_epi16(_mm256_maddubs_epi16(w, y), ones);
            }
            let mut dots = unsafe { lane_sums(&products) };
            let (dw, mw) = unsafe { scales(first, offsets) };
            let dy = _mm256_set1_ps(acts.d[a]);
            let term = match format {
                Format::Q4_1 => _mm256_add_ps(
                    _mm256_mul_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(dots), dw), dy),
                    _mm256_mul_ps(mw, _mm256_set1_ps(acts.s[a])),
                ),
                Format::Q8_0 => unreachable!("Q8_0 returned above"),
                Format::Q5_0 => {
                    // Σ (u − 16)·y = Σ u·y − 16·Σ y, exact in integers.
                    dots = _mm256_sub_epi32(dots, _mm256_set1_epi32(16 * acts.sums[a]));
                    _mm256_mul_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(dots), dw), dy)
                }
            };
            acc = _mm256_add_ps(acc, term);
        }
        // SAFETY: `sums` holds eight f32.
        unsafe { _mm256_storeu_ps(sums.as_mut_ptr(), acc) };
    }
    /// One Q8_0 output: weight row `weights` (its blocks from the start) with activation row `row`, in
    /// the arithmetic of candle's AVX2 `vec_dot_q8_0_q8_0`: per block the scale product `d_w · d_a`, the
    /// eight pair sums of `|w| · sign(a, w)` (saturating like it), a fused multiply-add into eight lanes;
    /// then its horizontal sum.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C; `weights` holds `acts.blocks` blocks; `acts` holds row `row`.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn dot_q8_0(weights: &[u8], acts: &Activations, row: usize) -> f32 {
        assert!(weights.len() >= acts.blocks * 34);
        assert!(acts.d.len() >= (row + 1) * acts.blocks);
        let ones = _mm256_set1_epi16(1);
        let mut acc = _mm256_setzero_ps();
        for b in 0..acts.blocks {
            let a = row * acts.blocks + b;
            // SAFETY: block `b` lies inside `weights` and activation block `a` inside `acts.qs`.
            let block = unsafe { weights.as_ptr().add(b * 34) };
            let bits = unsafe { std::ptr::read_unaligned(block.cast::<u16>()) };
            let dw = _mm_cvtss_f32(_mm_cvtph_ps(_mm_cvtsi32_si128(i32::from(bits))));
            let d = _mm256_set1_ps(dw * acts.d[a]);
            let x = unsafe { _mm256_loadu_si256(block.add(2).cast()) };
            let y = unsafe { _mm256_loadu_si256(acts.qs.as_ptr().add(a * BLOCK).cast()) };
            let dot = _mm256_maddubs_epi16(_mm256_sign_epi8(x, x), _mm256_sign_epi8(y, x));
            let q = _mm256_cvtepi32_ps(_mm256_madd_epi16(ones, dot));
            acc = _mm256_fmadd_ps(d, q, acc);
        }
        let sum = _mm_add_ps(_mm256_extractf128_ps::<1>(acc), _mm256_castps256_ps128(acc));
        let sum = _mm_add_ps(sum, _mm_movehl_ps(sum, sum));
        _mm_cvtss_f32(_mm_add_ss(sum, _mm_movehdup_ps(sum)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Seeded values in about [-2, 2] (a small linear congruential generator).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }

    /// Our product against candle's `QMatMul` on the same quantized weights: equal bit for bit.
    fn compare(dtype: GgmlDType, outputs: usize, inputs: usize, rows: usize) {
        let device = Device::Cpu;
        let w = Tensor::from_vec(values(outputs * inputs, 7), (outputs, inputs), &device).unwrap();
        let q = || QTensor::quantize(&w, dtype).unwrap();
        let ours = QLinear::from_qtensor(q()).unwrap();
        if simd_available() {
            assert!(
                matches!(ours, QLinear::Simd(_)),
                "{dtype:?} uses our kernel"
            );
        }
        let theirs = QMatMul::from_qtensor(q()).unwrap();
        let mut x = values(rows * inputs, 11);
        // A zero block and a block of one large value: the scale edge cases of the 8-bit quantization.
        x[..BLOCK].fill(0.0);
        x[BLOCK] = 1e4;
        let x = Tensor::from_vec(x, (1, rows, inputs), &device).unwrap();
        let a = ours.forward(&x).unwrap();
        let b = theirs.forward(&x).unwrap();
        assert_eq!(a.dims(), [1, rows, outputs]);
        let (a, b) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        for (i, (p, q)) in a.iter().zip(&b).enumerate() {
            assert_eq!(
                p.to_bits(),
                q.to_bits(),
                "{dtype:?} {outputs}x{inputs}, {rows} rows: value {i}: ours {p}, candle {q}"
            );
        }
    }

    #[test]
    fn q4_1_products_equal_candles_bit_for_bit() {
        for (outputs, inputs, rows) in [(192, 576, 1), (64, 64, 3), (13, 128, 2), (5, 64, 1)] {
            compare(GgmlDType::Q4_1, outputs, inputs, rows);
        }
    }

    #[test]
    fn q5_0_products_equal_candles_bit_for_bit() {
        for (outputs, inputs, rows) in [(256, 640, 1), (64, 64, 3), (13, 128, 2), (5, 64, 1)] {
            compare(GgmlDType::Q5_0, outputs, inputs, rows);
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
    fn q8_0_products_equal_candles_bit_for_bit() {
        for (outputs, inputs, rows) in [(192, 576, 1), (64, 64, 3), (13, 128, 2), (5, 64, 1)] {
            compare(GgmlDType::Q8_0, outputs, inputs, rows);
        }
    }

    #[test]
    fn other_formats_use_candles_product() {
        let w = Tensor::from_vec(values(256 * 32, 1), (32, 256), &Device::Cpu).unwrap();
        let layer = QLinear::from_qtensor(QTensor::quantize(&w, GgmlDType::Q4K).unwrap()).unwrap();
        assert!(matches!(layer, QLinear::Candle(_)));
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
