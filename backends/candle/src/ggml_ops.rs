//! Float operations in the arithmetic of ggml's CPU code (llama.cpp), for operations whose outputs the
//! next quantized product rounds to 8 bits (`kernels.rs`): there a difference in an input's last bit can
//! become a difference of a whole 8-bit step, which the following layers amplify.
//!
//! - [`RmsNorm`]: ggml's `rms_norm` and the multiplication by the weight that follows it in llama.cpp's
//!   graphs: the squares rounded to f32 and summed in f64 in order, `mean` rounded to f32,
//!   `scale = 1 / sqrt(mean + eps)` in f32, `y = (x · scale) · w`. candle-nn's `rms_norm` sums in f32 and
//!   divides by the root, which differs in the last bits.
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
    use candle_core::Device;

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
            let graph = sys::ggml_new_graph(ctx);
            sys::ggml_build_forward_expand(graph, out);
            sys::ggml_graph_compute_with_ctx(ctx, graph, 1);
            let values = std::slice::from_raw_parts(sys::ggml_get_data_f32(out), x.len()).to_vec();
            sys::ggml_free(ctx);
            values
        }
    }

    /// Seeded values in about [-scale, scale].
    fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
            })
            .collect()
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
