//! What the crate's unit tests share: seeded inputs, the largest difference between two tensors, and
//! running a ggml graph (linked in through llama.cpp) to compare with.

use candle_core::Tensor;

/// Seeded values in about [-scale, scale] (a small linear congruential generator).
pub(crate) fn scaled_values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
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

/// The largest absolute difference between two f32 tensors of the same shape.
pub(crate) fn largest_difference(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Computes `out` in ggml's context `ctx` on one thread, frees the context and returns `out`'s first
/// `len` values.
///
/// # Safety
/// `ctx` is a live context made by `ggml_init` that holds `out` with at least `len` f32 values.
pub(crate) unsafe fn ggml_compute(
    ctx: *mut llama_cpp_sys_2::ggml_context,
    out: *mut llama_cpp_sys_2::ggml_tensor,
    len: usize,
) -> Vec<f32> {
    // SAFETY: the caller's contract.
    unsafe { ggml_compute_all(ctx, &[(out, len)]) }.remove(0)
}

/// The same for several outputs of one graph, in order.
///
/// # Safety
/// As [`ggml_compute`], for every output.
pub(crate) unsafe fn ggml_compute_all(
    ctx: *mut llama_cpp_sys_2::ggml_context,
    outs: &[(*mut llama_cpp_sys_2::ggml_tensor, usize)],
) -> Vec<Vec<f32>> {
    use llama_cpp_sys_2 as sys;
    // SAFETY: the caller's contract; the values are copied out before the context is freed.
    unsafe {
        let graph = sys::ggml_new_graph(ctx);
        for &(out, _) in outs {
            sys::ggml_build_forward_expand(graph, out);
        }
        sys::ggml_graph_compute_with_ctx(ctx, graph, 1);
        let values = outs
            .iter()
            .map(|&(out, len)| {
                std::slice::from_raw_parts(sys::ggml_get_data_f32(out), len).to_vec()
            })
            .collect();
        sys::ggml_free(ctx);
        values
    }
}

/// Whether a test may compare this crate's vectorised ggml arithmetic (`ggml_vec.rs`) with the linked
/// ggml bit for bit: `false` on a CPU without AVX2 and FMA (the scalar paths run, checked against float64
/// references instead). Panics when the CPU has them but the linked llama.cpp build does not use them:
/// that would compare nothing, which must not pass as a comparison.
pub(crate) fn ggml_runs_our_vector_arithmetic() -> bool {
    if !crate::kernels::simd_available() {
        return false;
    }
    use llama_cpp_sys_2 as sys;
    // SAFETY: plain queries of ggml's build.
    let built = unsafe { sys::ggml_cpu_has_avx2() != 0 && sys::ggml_cpu_has_fma() != 0 };
    assert!(
        built,
        "this CPU has AVX2 and FMA but the linked llama.cpp build does not use them: build llama.cpp \
         for this CPU (GGML_NATIVE) to compare with ggml's arithmetic"
    );
    true
}
