//! Helpers shared by the candle backend's integration tests: writing GGUF files (metadata-only files for the
//! load errors, edited copies of a fixture for the parity and LoRA tests).
#![allow(dead_code)]

use std::path::Path;

use ambres_core::model::{Message, TokenModel, TokenSession};
use candle_core::quantized::{GgmlDType, QTensor, gguf_file};
use candle_core::{Device, Tensor};

/// Writes a GGUF at `path`: `metadata`, then `tensors` in order.
pub fn write_gguf(
    path: &Path,
    metadata: &[(&str, &gguf_file::Value)],
    tensors: &[(&str, &QTensor)],
) {
    let mut file = std::fs::File::create(path).unwrap();
    gguf_file::write(&mut file, metadata, tensors).unwrap();
}

/// A copy of the GGUF at `from` written to `to` with the same metadata: each tensor (by name, in name order)
/// dequantized, passed through `edit(name, tensor)`, and stored as F32; `None` leaves it out.
pub fn rewrite_gguf(from: &Path, to: &Path, edit: &dyn Fn(&str, Tensor) -> Option<Tensor>) {
    let cpu = Device::Cpu;
    let mut file = std::fs::File::open(from).unwrap();
    let content = gguf_file::Content::read(&mut file).unwrap();
    let mut names: Vec<&String> = content.tensor_infos.keys().collect();
    names.sort();
    let mut tensors: Vec<(&str, QTensor)> = Vec::with_capacity(names.len());
    for name in names {
        let tensor = content.tensor(&mut file, name, &cpu).unwrap();
        if let Some(edited) = edit(name, tensor.dequantize(&cpu).unwrap()) {
            tensors.push((name, QTensor::quantize(&edited, GgmlDType::F32).unwrap()));
        }
    }
    let metadata: Vec<(&str, &gguf_file::Value)> = content
        .metadata
        .iter()
        .map(|(k, v)| (k.as_str(), v))
        .collect();
    let refs: Vec<(&str, &QTensor)> = tensors.iter().map(|(n, t)| (*n, t)).collect();
    write_gguf(to, &metadata, &refs);
}

/// The tensor names [`context_sensitive`] changes in a GGUF: the token embeddings, and the suffixes of the
/// attention's value and output projections.
pub const GGUF_CONTEXT_TENSORS: [&str; 3] =
    ["token_embd.weight", "attn_v.weight", "attn_output.weight"];

/// Tensor `name` of the tiny random model changed so that the context reaches the logits: the tiny model keeps
/// a constant 20 in dimension 0 of every embedding, which after RMSNorm drowns the context. The embeddings
/// (`names[0]`) get that dimension × 0.05, and tensors ending in `names[1]` or `names[2]` (the attention's
/// value and output projections) × 3; others are returned as they are.
pub fn context_sensitive(name: &str, tensor: Tensor, names: [&str; 3]) -> Tensor {
    let [embeddings, value, output] = names;
    if name == embeddings {
        let columns = tensor.dims()[1];
        let mut factors = vec![1.0f32; columns];
        factors[0] = 0.05;
        let factors = Tensor::from_vec(factors, columns, tensor.device()).unwrap();
        tensor.broadcast_mul(&factors).unwrap()
    } else if name.ends_with(value) || name.ends_with(output) {
        (tensor * 3.0).unwrap()
    } else {
        tensor
    }
}

/// The largest logit difference between two models over `steps` greedy steps from `messages` (both fed
/// `b`'s most likely token), and the largest |logit| seen. Panics when the two prompts' lengths differ.
pub fn largest_step_difference<A: TokenModel, B: TokenModel>(
    a: &A,
    b: &B,
    messages: &[Message],
    steps: usize,
) -> (f32, f32) {
    let (mut sa, mut sb) = (a.start(messages).unwrap(), b.start(messages).unwrap());
    let (mut worst, mut spread) = (0.0f32, 0.0f32);
    for _ in 0..steps {
        let (x, y) = (sa.logits().unwrap().to_vec(), sb.logits().unwrap().to_vec());
        let n = x.len().min(y.len());
        let (x, y) = (&x[..n], &y[..n]);
        spread = y.iter().fold(spread, |m, v| m.max(v.abs()));
        worst = x
            .iter()
            .zip(y)
            .fold(worst, |m, (p, q)| m.max((p - q).abs()));
        let next = (0..n)
            .max_by(|&i, &j| y[i].total_cmp(&y[j]).then(j.cmp(&i)))
            .unwrap() as u32;
        sa.accept(next).unwrap();
        sb.accept(next).unwrap();
    }
    (worst, spread)
}

/// Whether candle's ports of ggml's CPU arithmetic and the linked llama.cpp compute the same on this
/// machine: the CPU has AVX2, FMA and F16C (candle's ports run) and llama.cpp was built to use AVX2 and FMA.
/// Elsewhere candle's scalar paths agree with ggml's only within a few ulps, which the 8-bit rounding of
/// activations amplifies.
pub fn same_arithmetic() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let cpu = is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
            && is_x86_feature_detected!("f16c");
        // SAFETY: plain queries of how ggml was built.
        let built = unsafe {
            llama_cpp_sys_2::ggml_cpu_has_avx2() != 0 && llama_cpp_sys_2::ggml_cpu_has_fma() != 0
        };
        cpu && built
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}
