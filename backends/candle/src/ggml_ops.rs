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
//! Other devices and dtypes use candle's operation.

use candle_core::quantized::QTensor;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};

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
            let (x0, x1) = (src[2 * k], src[2 * k + 1]);
            dst[2 * k] = x0.mul_add(c[k], -(x1 * s[k]));
            dst[2 * k + 1] = x0.mul_add(s[k], x1 * c[k]);
        }
    }
    Tensor::from_vec(out, (batch, heads, length, dim), x.device())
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

    /// Computes `out` in ggml's context `ctx` on one thread, frees the context and returns `out`'s first
    /// `len` values.
    ///
    /// # Safety
    /// `ctx` is a live context made by `ggml_init` that holds `out` with at least `len` f32 values.
    unsafe fn compute(
        ctx: *mut llama_cpp_sys_2::ggml_context,
        out: *mut llama_cpp_sys_2::ggml_tensor,
        len: usize,
    ) -> Vec<f32> {
        use llama_cpp_sys_2 as sys;
        // SAFETY: the caller's contract; the values are copied out before the context is freed.
        unsafe {
            let graph = sys::ggml_new_graph(ctx);
            sys::ggml_build_forward_expand(graph, out);
            sys::ggml_graph_compute_with_ctx(ctx, graph, 1);
            let values = std::slice::from_raw_parts(sys::ggml_get_data_f32(out), len).to_vec();
            sys::ggml_free(ctx);
            values
        }
    }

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

    /// ggml's `rope_ext` in its normal mode (adjacent pairs), positions `0..length`, on `x` laid out as
    /// (length, heads, dim).
    fn ggml_rope(x: &[f32], heads: usize, length: usize, dim: usize, base: f32) -> Vec<f32> {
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
                0,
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
            let theirs = ggml_rope(&x, heads, length, dim, base);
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
