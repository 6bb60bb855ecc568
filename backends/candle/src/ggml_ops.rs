//! Float operations in the arithmetic of ggml's CPU code (llama.cpp), for operations whose outputs the
//! next quantized product rounds to 8 bits (`kernels.rs`): there a difference in an input's last bit can
//! become a difference of a whole 8-bit step, which the following layers amplify.
//!
//! - [`RmsNorm`]: ggml's `rms_norm` and the multiplication by the weight that follows it in llama.cpp's
//!   graphs: the squares rounded to f32 and summed in f64 in order, `mean` rounded to f32,
//!   `scale = 1 / sqrt(mean + eps)` in f32, `y = (x · scale) · w`. candle-nn's `rms_norm` sums in f32 and
//!   divides by the root, which differs in the last bits.
//!
//! - [`rope_interleaved`]: rotary positions over adjacent pairs (ggml's normal mode, the llama family) with
//!   ggml's fused rotation: `x0' = fma(x0, cos, −(x1 · sin))`, `x1' = fma(x0, sin, x1 · cos)`, the form
//!   llama.cpp's build of `rope_ext` computes (GCC contracts the C expression; checked against it by the
//!   tests). candle-nn's `rope_i` rounds both products.
//!
//! - [`rope_halves`]: the same over the two halves of each head (ggml's NeoX mode, Gemma 3): element `k`
//!   pairs with `k + dim / 2`. candle-nn's `rope` rounds both products too.
//!
//! - [`swiglu`]: the gated feed-forward's `silu(gate) · up`, ggml's `swiglu_split`
//!   ([`ggml_vec::swiglu_row`]: its vectorised exponential). candle-nn's `silu` times `up` differs in the
//!   last bits on about a quarter of the values.
//!
//! - [`geglu`]: GELU (tanh approximation) of the gate times the up projection, as ggml's `geglu_split`
//!   computes it on the CPU (`GGML_GELU_FP16`): a gate of at most −10 gives 0, one of at least 10 gives
//!   `gate · up`, any other is rounded to f16 and looked up in a table of `f16(gelu(v))` for every f16 `v`,
//!   widened and multiplied by `up`. The table is computed here once (64 Ki values) with ggml's formula
//!   `0.5 · v · (1 + tanh(√(2/π) · v · (1 + 0.044715 · v²)))` in f32, `1 + 0.044715 · v · v` fused as GCC
//!   contracts it, `tanh` from the C library as ggml's. candle's `gelu` computes the formula on the f32
//!   gate, which differs from the table's f16 steps by up to about 1e-3 relative.
//!
//! Other devices and dtypes use candle's operation. The attention's float operations are in
//! `ggml_attention.rs`.

use candle_core::quantized::QTensor;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use half::f16;

use crate::ggml_vec;

/// RMS normalization over the last dimension, times a weight (as candle-transformers'
/// `quantized_nn::RmsNorm`, in ggml's arithmetic on the CPU).
#[derive(Clone, Debug)]
pub(crate) struct RmsNorm {
    /// The weight, dequantized (one value per feature).
    weight: Tensor,
    eps: f32,
}

impl RmsNorm {
    /// The norm with weight `weight` (as stored in the GGUF) and epsilon `eps` (ggml keeps it as f32).
    pub(crate) fn from_qtensor(weight: QTensor, eps: f64) -> Result<Self> {
        let weight = weight.dequantize(&weight.device())?;
        Ok(RmsNorm {
            weight,
            eps: eps as f32,
        })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() && x.dtype() == DType::F32 && self.weight.dtype() == DType::F32 {
            x.contiguous()?
                .apply_op2_no_bwd(&self.weight, &RmsNormOp { eps: self.eps })
        } else {
            candle_nn::ops::rms_norm(x, &self.weight, self.eps)
        }
    }
}

/// Rotary positions on adjacent pairs of `x` (batch, heads, length, dim) with `cos` and `sin` (length,
/// dim / 2), in ggml's arithmetic on the CPU (candle-nn's `rope_i` elsewhere).
pub(crate) fn rope_interleaved(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        return candle_nn::rotary_emb::rope_i(x, cos, sin);
    }
    rope(x, cos, sin, false)
}

/// Rotary positions on the halves of `x` (batch, heads, length, dim): element `k` with `k + dim / 2`,
/// with `cos` and `sin` (length, dim / 2), in ggml's arithmetic on the CPU (candle-nn's `rope` elsewhere).
pub(crate) fn rope_halves(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        return candle_nn::rotary_emb::rope(x, cos, sin);
    }
    rope(x, cos, sin, true)
}

/// [`rope_interleaved`] (`halves` false) or [`rope_halves`] on the CPU in f32.
fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, halves: bool) -> Result<Tensor> {
    let (batch, heads, length, dim) = x.dims4()?;
    let pairs = dim / 2;
    if dim % 2 != 0 || cos.dims() != [length, pairs] || sin.dims() != [length, pairs] {
        candle_core::bail!(
            "rope: input {:?} does not match tables {:?} and {:?}",
            x.shape(),
            cos.shape(),
            sin.shape()
        )
    }
    let values = x.flatten_all()?.to_vec1::<f32>()?;
    let (cos, sin) = (
        cos.flatten_all()?.to_vec1::<f32>()?,
        sin.flatten_all()?.to_vec1::<f32>()?,
    );
    let mut out = vec![0f32; values.len()];
    for (row, (src, dst)) in values
        .chunks_exact(dim)
        .zip(out.chunks_exact_mut(dim))
        .enumerate()
    {
        let at = row % length * pairs;
        let (c, s) = (&cos[at..at + pairs], &sin[at..at + pairs]);
        for k in 0..pairs {
            let (i0, i1) = if halves {
                (k, k + pairs)
            } else {
                (2 * k, 2 * k + 1)
            };
            let (x0, x1) = (src[i0], src[i1]);
            dst[i0] = x0.mul_add(c[k], -(x1 * s[k]));
            dst[i1] = x0.mul_add(s[k], x1 * c[k]);
        }
    }
    Tensor::from_vec(out, (batch, heads, length, dim), x.device())
}

/// `silu(gate) · up` elementwise (tensors of one shape), as ggml's `swiglu_split` computes it on the CPU
/// (candle's `silu` and product elsewhere).
pub(crate) fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    let on_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    if on_cpu(gate) && on_cpu(up) {
        gate.contiguous()?
            .apply_op2_no_bwd(&up.contiguous()?, &SwigluOp)
    } else {
        candle_nn::ops::silu(gate)? * up
    }
}

/// The CPU operation behind [`swiglu`].
struct SwigluOp;

impl CustomOp2 for SwigluOp {
    fn name(&self) -> &'static str {
        "ggml-swiglu"
    }

    fn cpu_fwd(
        &self,
        gate: &CpuStorage,
        gate_layout: &Layout,
        up: &CpuStorage,
        up_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(gate), CpuStorage::F32(up)) = (gate, up) else {
            candle_core::bail!("ggml-swiglu takes f32 tensors")
        };
        let (Some((g0, g1)), Some((u0, u1))) = (
            gate_layout.contiguous_offsets(),
            up_layout.contiguous_offsets(),
        ) else {
            candle_core::bail!("ggml-swiglu takes contiguous tensors")
        };
        if gate_layout.shape() != up_layout.shape() {
            candle_core::bail!(
                "ggml-swiglu: gate {:?} and up {:?} differ in shape",
                gate_layout.shape(),
                up_layout.shape()
            )
        }
        let (gate, up) = (&gate[g0..g1], &up[u0..u1]);
        // ggml works row by row: where the vectorised part of a row ends depends on the row's width.
        let width = gate_layout
            .shape()
            .dims()
            .last()
            .copied()
            .unwrap_or(1)
            .max(1);
        let mut out = vec![0f32; gate.len()];
        for ((dst, g), u) in out
            .chunks_mut(width)
            .zip(gate.chunks(width))
            .zip(up.chunks(width))
        {
            ggml_vec::swiglu_row(g, u, dst);
        }
        Ok((CpuStorage::F32(out), gate_layout.shape().clone()))
    }
}

/// `gelu(gate) · up` for tensors of the same shape, in ggml's arithmetic on the CPU (f32; candle's `gelu`
/// times `up` elsewhere).
pub(crate) fn geglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if !gate.device().is_cpu() || gate.dtype() != DType::F32 || up.dtype() != DType::F32 {
        return gate.gelu()? * up;
    }
    if gate.shape() != up.shape() {
        candle_core::bail!(
            "geglu: gate {:?} and up {:?} differ in shape",
            gate.shape(),
            up.shape()
        )
    }
    let (g, u) = (
        gate.flatten_all()?.to_vec1::<f32>()?,
        up.flatten_all()?.to_vec1::<f32>()?,
    );
    let table = gelu_table();
    let out: Vec<f32> = g
        .iter()
        .zip(&u)
        .map(|(&x, &up)| {
            if x <= -10.0 {
                0.0
            } else if x >= 10.0 {
                x * up
            } else {
                table[usize::from(f16::from_f32(x).to_bits())] * up
            }
        })
        .collect();
    Tensor::from_vec(out, gate.shape(), gate.device())
}

/// ggml's GELU (tanh approximation) of one f32, as its CPU code evaluates it (see the module header).
fn gelu_f32(v: f32) -> f32 {
    // √(2/π) as f32 (ggml writes it with more digits; the same f32).
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    const COEF_A: f32 = 0.044_715;
    let inner = (COEF_A * v).mul_add(v, 1.0);
    0.5 * v * (1.0 + (SQRT_2_OVER_PI * v * inner).tanh())
}

/// `f16(gelu(v))` widened to f32, for every f16 `v` by its bits (ggml's `ggml_table_gelu_f16`).
fn gelu_table() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        (0..=u16::MAX)
            .map(|bits| f16::from_f32(gelu_f32(f16::from_bits(bits).to_f32())).to_f32())
            .collect()
    })
}

/// The CPU operation behind [`RmsNorm`].
struct RmsNormOp {
    eps: f32,
}

impl CustomOp2 for RmsNormOp {
    fn name(&self) -> &'static str {
        "ggml-rms-norm"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(w)) = (x, w) else {
            candle_core::bail!("ggml-rms-norm takes f32 input and weight")
        };
        let (Some((x0, x1)), Some((w0, w1))) =
            (x_layout.contiguous_offsets(), w_layout.contiguous_offsets())
        else {
            candle_core::bail!("ggml-rms-norm takes contiguous tensors")
        };
        let (x, w) = (&x[x0..x1], &w[w0..w1]);
        let width = w.len();
        if width == 0 || x_layout.shape().dims().last() != Some(&width) {
            candle_core::bail!(
                "ggml-rms-norm: input {:?} does not end in the weight's {width} features",
                x_layout.shape()
            )
        }
        let mut out = vec![0f32; x.len()];
        for (row, dst) in x.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
            rms_norm_row(row, w, self.eps, dst);
        }
        Ok((CpuStorage::F32(out), x_layout.shape().clone()))
    }
}

/// One row of [`RmsNorm`] in ggml's order of operations.
fn rms_norm_row(x: &[f32], w: &[f32], eps: f32, dst: &mut [f32]) {
    let mut sum = 0f64;
    for &v in x {
        sum += f64::from(v * v);
    }
    let mean = (sum / x.len() as f64) as f32;
    let scale = 1.0f32 / (mean + eps).sqrt();
    for ((d, &v), &w) in dst.iter_mut().zip(x).zip(w) {
        *d = v * scale * w;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::scaled_values as values;
    use candle_core::Device;

    use crate::test_util::ggml_compute as compute;

    /// ggml's `rms_norm` followed by `mul` (llama.cpp's norm), computed by ggml (linked in through
    /// llama.cpp) on one CPU thread: `rows` rows of `x`.
    fn ggml_rms_norm(x: &[f32], w: &[f32], eps: f32) -> Vec<f32> {
        use llama_cpp_sys_2 as sys;
        let (width, rows) = (w.len(), x.len() / w.len());
        // SAFETY: a private ggml context sized for the three tensors and the graph; every tensor is
        // written before the graph runs and read within its size; the context is freed at the end.
        unsafe {
            sys::ggml_cpu_init();
            let ctx = sys::ggml_init(sys::ggml_init_params {
                mem_size: 4 * (x.len() * 3 + width) + (1 << 20),
                mem_buffer: std::ptr::null_mut(),
                no_alloc: false,
            });
            assert!(!ctx.is_null());
            let a = sys::ggml_new_tensor_2d(ctx, sys::GGML_TYPE_F32, width as i64, rows as i64);
            let b = sys::ggml_new_tensor_1d(ctx, sys::GGML_TYPE_F32, width as i64);
            std::ptr::copy_nonoverlapping(x.as_ptr(), sys::ggml_get_data_f32(a), x.len());
            std::ptr::copy_nonoverlapping(w.as_ptr(), sys::ggml_get_data_f32(b), width);
            let out = sys::ggml_mul(ctx, sys::ggml_rms_norm(ctx, a, eps), b);
            compute(ctx, out, x.len())
        }
    }

    #[test]
    fn rms_norm_equals_ggmls_bit_for_bit() {
        let device = Device::Cpu;
        // SmolLM2's width and Gemma 3 270M's, rows of very different sizes.
        for (width, rows) in [(576, 3), (640, 2), (64, 5)] {
            let mut x = values(width * rows, 3, 4.0);
            x[..width].iter_mut().for_each(|v| *v *= 1e-3);
            let w = values(width, 5, 2.0);
            let norm = RmsNorm {
                weight: Tensor::from_vec(w.clone(), width, &device).unwrap(),
                eps: 1e-5,
            };
            let ours = norm
                .forward(&Tensor::from_vec(x.clone(), (rows, width), &device).unwrap())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let theirs = ggml_rms_norm(&x, &w, 1e-5);
            for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "{width}x{rows}, value {i}: ours {a}, ggml {b}"
                );
            }
            // candle-nn's differs in the last bits on some values (why this module exists).
            let candle = candle_nn::ops::rms_norm(
                &Tensor::from_vec(x, (rows, width), &device).unwrap(),
                &norm.weight,
                1e-5,
            )
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
            let differing = candle.iter().zip(&theirs).filter(|(a, b)| a != b).count();
            eprintln!(
                "{width}x{rows}: candle-nn's rms_norm differs from ggml's on {differing} of {} values",
                theirs.len()
            );
        }
    }

    /// ggml's `rope_ext` in `mode` (0: normal, adjacent pairs; 2: NeoX, halves), positions `0..length`, on
    /// `x` laid out as (length, heads, dim).
    fn ggml_rope(
        x: &[f32],
        (heads, length, dim): (usize, usize, usize),
        base: f32,
        mode: i32,
    ) -> Vec<f32> {
        use llama_cpp_sys_2 as sys;
        // SAFETY: a private ggml context sized for the tensors and the graph; each tensor written within
        // its size before the graph runs; freed at the end.
        unsafe {
            sys::ggml_cpu_init();
            let ctx = sys::ggml_init(sys::ggml_init_params {
                mem_size: 8 * x.len() + (1 << 20),
                mem_buffer: std::ptr::null_mut(),
                no_alloc: false,
            });
            assert!(!ctx.is_null());
            let a = sys::ggml_new_tensor_3d(
                ctx,
                sys::GGML_TYPE_F32,
                dim as i64,
                heads as i64,
                length as i64,
            );
            std::ptr::copy_nonoverlapping(x.as_ptr(), sys::ggml_get_data_f32(a), x.len());
            let positions = sys::ggml_new_tensor_1d(ctx, sys::GGML_TYPE_I32, length as i64);
            let p = sys::ggml_get_data(positions).cast::<i32>();
            for i in 0..length {
                *p.add(i) = i as i32;
            }
            let out = sys::ggml_rope_ext(
                ctx,
                a,
                positions,
                std::ptr::null_mut(),
                dim as i32,
                mode,
                8192,
                base,
                1.0,
                0.0,
                1.0,
                32.0,
                1.0,
            );
            compute(ctx, out, x.len())
        }
    }

    #[test]
    fn rotary_positions_equal_ggmls_bit_for_bit() {
        let device = Device::Cpu;
        // SmolLM2's head size and base, and a small one.
        for (heads, length, dim, base) in [(9, 40, 64, 100_000f32), (2, 7, 8, 10_000.0)] {
            let x = values(heads * length * dim, 7, 3.0);
            let (cos, sin) = crate::llama::rotary_tables(dim, base, length, &device).unwrap();
            let input = Tensor::from_vec(x.clone(), (1, length, heads, dim), &device)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap();
            let ours = rope_interleaved(&input, &cos, &sin)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let theirs = ggml_rope(&x, (heads, length, dim), base, 0);
            for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "{dim}: value {i}: ours {a}, ggml {b}"
                );
            }
        }
        let x = Tensor::zeros((1, 1, 3, 8), DType::F32, &device).unwrap();
        let (cos, sin) = crate::llama::rotary_tables(8, 10_000.0, 2, &device).unwrap();
        assert!(
            rope_interleaved(&x, &cos, &sin).is_err(),
            "tables for 2 positions, 3 given"
        );
    }

    /// ggml's `swiglu_split(gate, up)` on `rows` rows of `width`.
    fn ggml_swiglu(gate: &[f32], up: &[f32], width: usize) -> Vec<f32> {
        use llama_cpp_sys_2 as sys;
        let rows = gate.len() / width;
        // SAFETY: a private context sized for the tensors and the graph; each tensor written within its
        // size before the graph runs; freed by `compute`.
        unsafe {
            sys::ggml_cpu_init();
            let ctx = sys::ggml_init(sys::ggml_init_params {
                mem_size: 12 * gate.len() + (1 << 20),
                mem_buffer: std::ptr::null_mut(),
                no_alloc: false,
            });
            assert!(!ctx.is_null());
            let tensor = |data: &[f32]| {
                let t = sys::ggml_new_tensor_2d(ctx, sys::GGML_TYPE_F32, width as i64, rows as i64);
                std::ptr::copy_nonoverlapping(data.as_ptr(), sys::ggml_get_data_f32(t), data.len());
                t
            };
            let out = sys::ggml_swiglu_split(ctx, tensor(gate), tensor(up));
            compute(ctx, out, gate.len())
        }
    }

    #[test]
    fn swiglu_equals_ggmls_bit_for_bit() {
        if !crate::test_util::ggml_runs_our_vector_arithmetic() {
            return;
        }
        let device = Device::Cpu;
        // SmolLM2's feed-forward width, and widths whose rows end in a scalar tail.
        for (width, rows) in [(1536, 5), (203, 3), (5, 2)] {
            let gate = values(width * rows, 11, 9.0);
            let up = values(width * rows, 12, 3.0);
            let tensor =
                |v: &[f32]| Tensor::from_vec(v.to_vec(), (1, rows, width), &device).unwrap();
            let ours = swiglu(&tensor(&gate), &tensor(&up))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let theirs = ggml_swiglu(&gate, &up, width);
            for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "{width}x{rows}, value {i}: ours {a}, ggml {b}"
                );
            }
            let candle = (candle_nn::ops::silu(&tensor(&gate)).unwrap() * tensor(&up))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let differing = candle.iter().zip(&theirs).filter(|(a, b)| a != b).count();
            eprintln!(
                "{width}x{rows}: candle's silu · up differs from ggml's on {differing} of {} values",
                theirs.len()
            );
        }
        let (a, b) = (
            Tensor::zeros((2, 3), DType::F32, &device).unwrap(),
            Tensor::zeros((3, 2), DType::F32, &device).unwrap(),
        );
        assert!(swiglu(&a, &b).is_err(), "shapes differ");
    }

    #[test]
    fn rotary_halves_equal_ggmls_neox_mode_bit_for_bit() {
        let device = Device::Cpu;
        // Gemma 3 270M's head size with its two bases (4 query heads), and a small one.
        for (heads, length, dim, base) in [
            (4, 40, 256, 10_000f32),
            (4, 40, 256, 1_000_000.0),
            (3, 7, 8, 10_000.0),
        ] {
            let x = values(heads * length * dim, 9, 3.0);
            let (cos, sin) = crate::llama::rotary_tables(dim, base, length, &device).unwrap();
            let input = Tensor::from_vec(x.clone(), (1, length, heads, dim), &device)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap();
            let ours = rope_halves(&input, &cos, &sin)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let theirs = ggml_rope(&x, (heads, length, dim), base, 2);
            for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "{dim}/{base}: value {i}: ours {a}, ggml {b}"
                );
            }
            // candle-nn's rope on the same tables rounds its products: not always the same bits.
            let candle = candle_nn::rotary_emb::rope(&input, &cos, &sin)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let differing = candle.iter().zip(&theirs).filter(|(a, b)| a != b).count();
            eprintln!("{dim}/{base}: candle-nn's rope differs from ggml's on {differing} values");
        }
        let x = Tensor::zeros((1, 1, 3, 8), DType::F32, &device).unwrap();
        let (cos, sin) = crate::llama::rotary_tables(8, 10_000.0, 2, &device).unwrap();
        assert!(
            rope_halves(&x, &cos, &sin).is_err(),
            "tables for 2 positions, 3 given"
        );
    }

    /// ggml's `geglu_split(gate, up)` on one CPU thread.
    fn ggml_geglu(gate: &[f32], up: &[f32]) -> Vec<f32> {
        use llama_cpp_sys_2 as sys;
        let n = gate.len();
        // SAFETY: a private ggml context sized for the tensors and the graph; each tensor written within
        // its size before the graph runs; freed by `compute`.
        unsafe {
            sys::ggml_cpu_init();
            let ctx = sys::ggml_init(sys::ggml_init_params {
                mem_size: 16 * n + (1 << 20),
                mem_buffer: std::ptr::null_mut(),
                no_alloc: false,
            });
            assert!(!ctx.is_null());
            let a = sys::ggml_new_tensor_1d(ctx, sys::GGML_TYPE_F32, n as i64);
            let b = sys::ggml_new_tensor_1d(ctx, sys::GGML_TYPE_F32, n as i64);
            std::ptr::copy_nonoverlapping(gate.as_ptr(), sys::ggml_get_data_f32(a), n);
            std::ptr::copy_nonoverlapping(up.as_ptr(), sys::ggml_get_data_f32(b), n);
            compute(ctx, sys::ggml_geglu_split(ctx, a, b), n)
        }
    }

    fn geglu_values(gate: &[f32], up: &[f32]) -> Vec<f32> {
        let device = Device::Cpu;
        let (rows, width) = (2, gate.len() / 2);
        geglu(
            &Tensor::from_vec(gate.to_vec(), (rows, width), &device).unwrap(),
            &Tensor::from_vec(up.to_vec(), (rows, width), &device).unwrap(),
        )
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
    }

    #[test]
    fn geglu_equals_ggmls_bit_for_bit() {
        // Every f16 value as a gate (the whole table, up = 1), then seeded gates and ups around and past
        // the table's ends (±10).
        let mut gate: Vec<f32> = (0..=u16::MAX)
            .map(|bits| f16::from_bits(bits).to_f32())
            .filter(|v| v.is_finite())
            .collect();
        gate.truncate(gate.len() / 2 * 2);
        let ones = vec![1f32; gate.len()];
        let mut gate2 = values(8192, 21, 12.0);
        gate2.extend([-10.0, 10.0, -10.000001, 9.999999, -9.99, 10.5, 0.0, -0.0]);
        let up2 = values(gate2.len(), 22, 3.0);
        for (gate, up) in [(&gate, &ones), (&gate2, &up2)] {
            let ours = geglu_values(gate, up);
            let theirs = ggml_geglu(gate, up);
            for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "gate {}, up {}: ours {a}, ggml {b}",
                    gate[i],
                    up[i]
                );
            }
        }
        // candle's gelu on the f32 gate: close to the table, not equal.
        let device = Device::Cpu;
        let candle = (Tensor::from_vec(gate2.clone(), gate2.len(), &device)
            .unwrap()
            .gelu()
            .unwrap()
            * Tensor::from_vec(up2.clone(), up2.len(), &device).unwrap())
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
        let ours = geglu_values(&gate2, &up2);
        let differing = candle.iter().zip(&ours).filter(|(a, b)| a != b).count();
        eprintln!(
            "candle's gelu · up differs from ggml's geglu on {differing} of {} values",
            ours.len()
        );
        for (a, b) in candle.iter().zip(&ours) {
            assert!(
                (a - b).abs() <= 2e-3 * (1.0 + b.abs()),
                "candle {a}, ours {b}"
            );
        }
    }

    #[test]
    fn geglu_refuses_different_shapes() {
        let device = Device::Cpu;
        let gate = Tensor::zeros((2, 4), DType::F32, &device).unwrap();
        let up = Tensor::zeros((2, 3), DType::F32, &device).unwrap();
        assert!(geglu(&gate, &up).is_err());
    }

    #[test]
    fn the_module_normalizes_every_row_and_refuses_a_wrong_width() {
        let device = Device::Cpu;
        let weight = QTensor::quantize(
            &Tensor::new(&[1.0f32, 0.5, 2.0, 1.0], &device).unwrap(),
            candle_core::quantized::GgmlDType::F32,
        )
        .unwrap();
        let norm = RmsNorm::from_qtensor(weight, 1e-6).unwrap();
        let x = Tensor::new(&[[1.0f32, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 1.0]], &device).unwrap();
        let ours = norm.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let candle = candle_nn::ops::rms_norm(&x, &norm.weight, 1e-6)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (a, b) in ours.iter().flatten().zip(candle.iter().flatten()) {
            assert!((a - b).abs() < 1e-6, "ours {a}, candle {b}");
        }
        let narrow = Tensor::new(&[[1.0f32, 2.0]], &device).unwrap();
        assert!(norm.forward(&narrow).is_err());
    }
}
