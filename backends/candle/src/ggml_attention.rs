//! Attention in the arithmetic of llama.cpp's graph without flash attention over an F32 KV cache
//! (`build_attn_mha`: `kq = mul_mat(k, q)`, `soft_max_ext(kq, mask, scale)`, `mul_mat(v, kq)` with the
//! values stored transposed), as ggml's CPU backend computes it, bit for bit:
//!
//! - [`scores`] (`kq`): q is a permuted view, never contiguous for a batch, and llamafile's tinyBLAS
//!   takes no single column, so ggml's `mul_mat` always computes these with `ggml_vec_dot_f32` over the
//!   head dimension ([`ggml_vec::dot`]).
//! - [`soft_max`]: the scale is applied inside (`x · scale + mask`), not divided out before; the row spans
//!   llama.cpp's `n_kv` cells: the cells in use rounded up to [`KV_PADDING`], the rest masked. Only where
//!   its vectorised part ends depends on that ([`ggml_vec::soft_max_row`]).
//! - [`weighted_values`]: the weights are contiguous, so a batch of two or more queries goes through
//!   tinyBLAS (one accumulator per output over the cells), a single query through `ggml_vec_dot_f32` over
//!   the `n_kv` cells (four accumulators; the masked cells add zeros). The products of a batch therefore
//!   differ from those of the same queries one at a time, as they do in llama.cpp.
//!
//! Grouped-query attention: query head `h` reads key/value head `h / (heads / kv_heads)` (ggml's
//! broadcast over dimension 2, candle-transformers' `repeat_kv` pairing), in place from the cache's view.
//! Other devices and dtypes use candle's operations.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Device, Layout, Result, Shape, Tensor};

use crate::ggml_vec;

/// What llama.cpp rounds the cells of its KV cache in use up to when it builds the attention graph
/// (`llama_kv_cache::get_n_kv`: at least 256 and a multiple of 256, at most the context size, which it
/// also rounds up to a multiple of 256). One sequence fills the cells in position order.
pub(crate) const KV_PADDING: usize = 256;

/// `q · kᵀ` (batch, heads, length, keys), unscaled, for queries (batch, heads, length, head_dim) and keys
/// (batch, kv_heads, keys, head_dim), as ggml's `mul_mat(k, q)` in llama.cpp's attention.
pub(crate) fn scores(q: &Tensor, k: &Tensor) -> Result<Tensor> {
    if cpu_f32(&[q, k]) {
        q.contiguous()?.apply_op2_no_bwd(k, &ScoresOp)
    } else {
        candle_scores(q, k)
    }
}

/// `softmax(scores · scale + mask)` over the last dimension of `scores` (batch, heads, length, keys), with
/// an additive `mask` (length, keys) of 0 and −∞ shared by every head, as ggml's `soft_max_ext` computes
/// llama.cpp's attention rows.
pub(crate) fn soft_max(scores: &Tensor, mask: Option<&Tensor>, scale: f32) -> Result<Tensor> {
    let op = SoftMaxOp { scale };
    if cpu_f32(&[scores]) && mask.is_none_or(|m| cpu_f32(&[m])) {
        let scores = scores.contiguous()?;
        return match mask {
            Some(mask) => scores.apply_op2_no_bwd(&mask.contiguous()?, &op),
            None => scores.apply_op1_no_bwd(&op),
        };
    }
    let scaled = (scores * f64::from(scale))?;
    let masked = match mask {
        Some(mask) => scaled.broadcast_add(mask)?,
        None => scaled,
    };
    candle_nn::ops::softmax_last_dim(&masked)
}

/// `weights · v` (batch, heads, length, head_dim) for attention weights (batch, heads, length, keys) over
/// the values (batch, kv_heads, keys, head_dim), as ggml's `mul_mat(v, kq)` in llama.cpp's attention.
pub(crate) fn weighted_values(weights: &Tensor, v: &Tensor) -> Result<Tensor> {
    if cpu_f32(&[weights, v]) {
        weights.contiguous()?.apply_op2_no_bwd(v, &ValuesOp)
    } else {
        candle_values(weights, v)
    }
}

/// llama.cpp's causal mask for `length` queries at positions `position..` over `position + length` keys:
/// 0 where the key is at or before the query, −∞ after.
pub(crate) fn causal_mask(length: usize, position: usize, device: &Device) -> Result<Tensor> {
    let keys = position + length;
    let values: Vec<f32> = (0..length)
        .flat_map(|i| {
            (0..keys).map(move |j| {
                if j <= position + i {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
        })
        .collect();
    Tensor::from_vec(values, (length, keys), device)
}

/// `q · kᵀ` with candle's product, the query heads that share a key/value head stacked as the rows of one
/// product against that head's keys.
pub(crate) fn candle_scores(q: &Tensor, k: &Tensor) -> Result<Tensor> {
    let (batch, heads, length, head_dim) = q.dims4()?;
    let (_, kv_heads, keys, _) = k.dims4()?;
    check_heads(heads, kv_heads)?;
    q.contiguous()?
        .reshape((batch, kv_heads, heads / kv_heads * length, head_dim))?
        .matmul(&k.t()?)?
        .reshape((batch, heads, length, keys))
}

/// `weights · v` with candle's product, grouped as [`candle_scores`].
pub(crate) fn candle_values(weights: &Tensor, v: &Tensor) -> Result<Tensor> {
    let (batch, heads, length, keys) = weights.dims4()?;
    let (_, kv_heads, _, head_dim) = v.dims4()?;
    check_heads(heads, kv_heads)?;
    weights
        .contiguous()?
        .reshape((batch, kv_heads, heads / kv_heads * length, keys))?
        .matmul(v)?
        .reshape((batch, heads, length, head_dim))
}

fn cpu_f32(tensors: &[&Tensor]) -> bool {
    tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

fn check_heads(heads: usize, kv_heads: usize) -> Result<()> {
    if kv_heads == 0 || !heads.is_multiple_of(kv_heads) {
        candle_core::bail!("{heads} query heads cannot share {kv_heads} key/value heads")
    }
    Ok(())
}

/// The f32 values of a four-dimensional CPU tensor whose rows (last dimension) are contiguous, such as
/// a view of the KV cache.
struct Rows<'a> {
    data: &'a [f32],
    start: usize,
    dims: [usize; 4],
    strides: [usize; 3],
}

impl<'a> Rows<'a> {
    fn new(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<Self> {
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("{what}: f32 expected")
        };
        let (&[d0, d1, d2, d3], &[s0, s1, s2, s3]) = (layout.dims(), layout.stride()) else {
            candle_core::bail!("{what}: four dimensions expected, got {:?}", layout.shape())
        };
        if s3 != 1 && d3 > 1 {
            candle_core::bail!("{what}: rows are not contiguous ({layout:?})")
        }
        let rows = Rows {
            data,
            start: layout.start_offset(),
            dims: [d0, d1, d2, d3],
            strides: [s0, s1, s2],
        };
        let last = rows.at(
            d0.saturating_sub(1),
            d1.saturating_sub(1),
            d2.saturating_sub(1),
        );
        if d0 * d1 * d2 > 0 && last + d3 > data.len() {
            candle_core::bail!("{what}: the layout {layout:?} runs past the storage")
        }
        Ok(rows)
    }

    fn at(&self, b: usize, h: usize, i: usize) -> usize {
        self.start + b * self.strides[0] + h * self.strides[1] + i * self.strides[2]
    }

    fn row(&self, b: usize, h: usize, i: usize) -> &'a [f32] {
        let at = self.at(b, h, i);
        &self.data[at..at + self.dims[3]]
    }
}

/// Runs `row(r, out_r)` for every output row `r` of `width` values on candle's CPU threads.
fn for_each_row(out: &mut [f32], width: usize, row: impl Fn(usize, &mut [f32]) + Sync) {
    let rows = out.len().checked_div(width).unwrap_or(0);
    let addr = out.as_mut_ptr() as usize;
    candle_core::utils::barrier_pool().execute_chunked(rows, |range| {
        for r in range {
            // SAFETY: row `r` (`width` values at `r · width`) lies within `out` and is written by this
            // work item alone.
            let dst =
                unsafe { std::slice::from_raw_parts_mut((addr as *mut f32).add(r * width), width) };
            row(r, dst);
        }
    });
}

/// The CPU operation behind [`scores`].
struct ScoresOp;

impl CustomOp2 for ScoresOp {
    fn name(&self) -> &'static str {
        "ggml-attention-scores"
    }

    fn cpu_fwd(
        &self,
        q: &CpuStorage,
        q_layout: &Layout,
        k: &CpuStorage,
        k_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (q, k) = (
            Rows::new(q, q_layout, "attention queries")?,
            Rows::new(k, k_layout, "attention keys")?,
        );
        let [batch, heads, length, head_dim] = q.dims;
        let [kb, kv_heads, keys, kd] = k.dims;
        check_heads(heads, kv_heads)?;
        if (kb, kd) != (batch, head_dim) {
            candle_core::bail!("queries {:?} and keys {:?} do not match", q.dims, k.dims)
        }
        let group = heads / kv_heads;
        let mut out = vec![0f32; batch * heads * length * keys];
        for_each_row(&mut out, keys, |r, dst| {
            let (b, h, i) = (r / (heads * length), r / length % heads, r % length);
            let query = q.row(b, h, i);
            for (j, o) in dst.iter_mut().enumerate() {
                *o = ggml_vec::dot(k.row(b, h / group, j), query);
            }
        });
        Ok((
            CpuStorage::F32(out),
            Shape::from((batch, heads, length, keys)),
        ))
    }
}

/// The CPU operation behind [`soft_max`] (with a mask as the second input).
struct SoftMaxOp {
    scale: f32,
}

impl SoftMaxOp {
    fn rows(&self, scores: &[f32], shape: &Shape, mask: Option<&[f32]>) -> Result<CpuStorage> {
        let Some(&keys) = shape.dims().last() else {
            candle_core::bail!("softmax of a scalar")
        };
        let length = shape.dims().iter().rev().nth(1).copied().unwrap_or(1);
        if mask.is_some_and(|m| m.len() != length * keys) {
            candle_core::bail!(
                "the attention mask holds {} values, {length} × {keys} expected",
                mask.map_or(0, <[f32]>::len)
            )
        }
        let padded = keys.next_multiple_of(KV_PADDING);
        let mut out = vec![0f32; scores.len()];
        for_each_row(&mut out, keys, |r, dst| {
            let mask = mask.map(|m| &m[r % length * keys..(r % length + 1) * keys]);
            let x = &scores[r * keys..(r + 1) * keys];
            ggml_vec::soft_max_row(x, self.scale, mask, padded, dst);
        });
        Ok(CpuStorage::F32(out))
    }
}

/// The contiguous f32 values of a CPU tensor.
fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(values), Some((start, end))) => Ok(&values[start..end]),
        _ => candle_core::bail!("{what}: contiguous f32 expected"),
    }
}

impl CustomOp1 for SoftMaxOp {
    fn name(&self) -> &'static str {
        "ggml-soft-max"
    }

    fn cpu_fwd(&self, scores: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let scores = contiguous_f32(scores, layout, "softmax input")?;
        Ok((
            self.rows(scores, layout.shape(), None)?,
            layout.shape().clone(),
        ))
    }
}

impl CustomOp2 for SoftMaxOp {
    fn name(&self) -> &'static str {
        "ggml-soft-max"
    }

    fn cpu_fwd(
        &self,
        scores: &CpuStorage,
        layout: &Layout,
        mask: &CpuStorage,
        mask_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let scores = contiguous_f32(scores, layout, "softmax input")?;
        let mask = contiguous_f32(mask, mask_layout, "attention mask")?;
        if mask_layout.dims().len() != 2 {
            candle_core::bail!(
                "the attention mask is (length, keys), got {:?}",
                mask_layout.shape()
            )
        }
        Ok((
            self.rows(scores, layout.shape(), Some(mask))?,
            layout.shape().clone(),
        ))
    }
}

/// The CPU operation behind [`weighted_values`].
struct ValuesOp;

impl CustomOp2 for ValuesOp {
    fn name(&self) -> &'static str {
        "ggml-attention-values"
    }

    fn cpu_fwd(
        &self,
        w: &CpuStorage,
        w_layout: &Layout,
        v: &CpuStorage,
        v_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (w, v) = (
            Rows::new(w, w_layout, "attention weights")?,
            Rows::new(v, v_layout, "attention values")?,
        );
        let [batch, heads, length, keys] = w.dims;
        let [vb, kv_heads, vk, head_dim] = v.dims;
        check_heads(heads, kv_heads)?;
        if (vb, vk) != (batch, keys) {
            candle_core::bail!("weights {:?} and values {:?} do not match", w.dims, v.dims)
        }
        let group = heads / kv_heads;
        // tinyBLAS takes a batch whose output rows (head_dim) come in fours.
        let tiled = length >= 2 && head_dim.is_multiple_of(4);
        let padded = keys.next_multiple_of(KV_PADDING);
        let mut out = vec![0f32; batch * heads * length * head_dim];
        for_each_row(&mut out, head_dim, |r, dst| {
            let (b, h, i) = (r / (heads * length), r / length % heads, r % length);
            let weights = w.row(b, h, i);
            let row = |j: usize| v.row(b, h / group, j);
            if tiled {
                ggml_vec::weighted_sum_tiled(weights, row, dst);
            } else {
                ggml_vec::weighted_sum_dot(weights, row, padded, dst);
            }
        });
        Ok((
            CpuStorage::F32(out),
            Shape::from((batch, heads, length, head_dim)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{ggml_compute_all, scaled_values as values};

    /// One attention layer's inputs as llama.cpp holds them: `length` queries at positions
    /// `position..`, a cache of `cells` cells of which the first `position + length` are in use (the rest
    /// hold stale values).
    struct Case {
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        position: usize,
        length: usize,
        cells: usize,
    }

    /// ggml's outputs for a case: `kq`, `soft_max_ext(kq, mask, scale)` and `mul_mat(v, kq)`, over the
    /// padded `n_kv` cells, laid out (query, head, …) as ggml's tensors are.
    struct Ggml {
        n_kv: usize,
        kq: Vec<f32>,
        weights: Vec<f32>,
        out: Vec<f32>,
    }

    impl Case {
        fn keys(&self) -> usize {
            self.position + self.length
        }

        /// (queries, keys in ggml's cache order [cell][kv head][dim], values [kv head][dim][cell]).
        fn inputs(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
            let Case {
                heads,
                kv_heads,
                head_dim,
                length,
                cells,
                ..
            } = *self;
            (
                values(length * heads * head_dim, 21, 2.0),
                values(cells * kv_heads * head_dim, 22, 2.0),
                values(kv_heads * head_dim * cells, 23, 1.0),
            )
        }

        /// llama.cpp's graph of `build_attn_mha` (no flash attention, F32 cache, values transposed) on
        /// one CPU thread.
        fn ggml(&self, scale: f32) -> Ggml {
            use llama_cpp_sys_2 as sys;
            let Case {
                heads,
                kv_heads,
                head_dim,
                position,
                length,
                cells,
            } = *self;
            let n_kv = self.keys().next_multiple_of(KV_PADDING).min(cells);
            let (q, k, v) = self.inputs();
            let (hd, kvh) = (head_dim as i64, kv_heads as i64);
            // SAFETY: a private context sized for every tensor and the graph; each input written within
            // its size before the graph runs; the context is freed by `ggml_compute_all`.
            unsafe {
                sys::ggml_cpu_init();
                let ctx = sys::ggml_init(sys::ggml_init_params {
                    mem_size: 4 * (q.len() + k.len() + v.len())
                        + 16 * (n_kv * length * heads + length * n_kv + length * heads * head_dim)
                        + (4 << 20),
                    mem_buffer: std::ptr::null_mut(),
                    no_alloc: false,
                });
                assert!(!ctx.is_null());
                let fill = |t: *mut sys::ggml_tensor, data: &[f32]| {
                    std::ptr::copy_nonoverlapping(
                        data.as_ptr(),
                        sys::ggml_get_data_f32(t),
                        data.len(),
                    );
                    t
                };
                let f32 = sys::GGML_TYPE_F32;
                let q = fill(
                    sys::ggml_new_tensor_3d(ctx, f32, hd, heads as i64, length as i64),
                    &q,
                );
                let k_cache = fill(sys::ggml_new_tensor_3d(ctx, f32, hd, kvh, cells as i64), &k);
                let v_cache = fill(sys::ggml_new_tensor_3d(ctx, f32, cells as i64, hd, kvh), &v);
                // The first n_kv cells, as `llama_kv_cache::get_k` / `get_v` view them.
                let k = sys::ggml_view_3d(
                    ctx,
                    k_cache,
                    hd,
                    kvh,
                    n_kv as i64,
                    4 * head_dim,
                    4 * head_dim * kv_heads,
                    0,
                );
                let v = sys::ggml_view_3d(
                    ctx,
                    v_cache,
                    n_kv as i64,
                    hd,
                    kvh,
                    4 * cells,
                    4 * cells * head_dim,
                    0,
                );
                let q = sys::ggml_permute(ctx, q, 0, 2, 1, 3);
                let k = sys::ggml_permute(ctx, k, 0, 2, 1, 3);
                let mask = sys::ggml_new_tensor_2d(ctx, f32, n_kv as i64, length as i64);
                let m: Vec<f32> = (0..length)
                    .flat_map(|i| {
                        (0..n_kv).map(move |j| {
                            if j <= position + i {
                                0.0
                            } else {
                                f32::NEG_INFINITY
                            }
                        })
                    })
                    .collect();
                fill(mask, &m);
                let kq = sys::ggml_mul_mat(ctx, k, q);
                let weights = sys::ggml_soft_max_ext(ctx, kq, mask, scale, 0.0);
                let out = sys::ggml_mul_mat(ctx, v, weights);
                let size = n_kv * length * heads;
                let mut all = ggml_compute_all(
                    ctx,
                    &[
                        (kq, size),
                        (weights, size),
                        (out, head_dim * length * heads),
                    ],
                );
                let out = all.pop().unwrap();
                let weights = all.pop().unwrap();
                Ggml {
                    n_kv,
                    kq: all.pop().unwrap(),
                    weights,
                    out,
                }
            }
        }

        /// The same inputs as candle tensors: queries (1, heads, length, dim) and strided views of the
        /// keys and values (1, kv_heads, keys, dim), as the cache hands them out.
        fn tensors(&self) -> (Tensor, Tensor, Tensor) {
            let Case {
                heads,
                kv_heads,
                head_dim,
                length,
                cells,
                ..
            } = *self;
            let device = Device::Cpu;
            let (q, k, v) = self.inputs();
            let q = Tensor::from_vec(q, (1, length, heads, head_dim), &device).unwrap();
            let k = Tensor::from_vec(k, (1, cells, kv_heads, head_dim), &device).unwrap();
            let v = Tensor::from_vec(v, (1, kv_heads, head_dim, cells), &device)
                .unwrap()
                .transpose(2, 3)
                .unwrap()
                .contiguous()
                .unwrap();
            (
                q.transpose(1, 2).unwrap().contiguous().unwrap(),
                k.transpose(1, 2)
                    .unwrap()
                    .narrow(2, 0, self.keys())
                    .unwrap(),
                v.narrow(2, 0, self.keys()).unwrap(),
            )
        }
    }

    /// Asserts that candle's `ours` (1, heads, length, width) equals, bit for bit, the first `width`
    /// values of each row of ggml's `theirs` (rows of `stride` values in the same order) and returns how
    /// many values candle's own operation `candle` differs in.
    fn assert_same(what: &str, ours: &Tensor, theirs: &[f32], stride: usize) {
        let width = ours.dim(3).unwrap();
        let ours = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(ours.len() / width * stride, theirs.len(), "{what}: sizes");
        for (r, (a, b)) in ours.chunks(width).zip(theirs.chunks(stride)).enumerate() {
            for (j, (x, y)) in a.iter().zip(b).enumerate() {
                assert_eq!(
                    x.to_bits(),
                    y.to_bits(),
                    "{what}, row {r}, value {j}: ours {x}, ggml {y}"
                );
            }
        }
    }

    /// Values of `a` that differ from `theirs` (rows of `stride`) in any bit.
    fn differing(a: &Tensor, theirs: &[f32], stride: usize) -> usize {
        let width = a.dim(3).unwrap();
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        a.chunks(width)
            .zip(theirs.chunks(stride))
            .map(|(x, y)| {
                x.iter()
                    .zip(y)
                    .filter(|(p, q)| p.to_bits() != q.to_bits())
                    .count()
            })
            .sum()
    }

    #[test]
    fn attention_equals_llama_cpps_graph_bit_for_bit() {
        if !crate::test_util::ggml_runs_our_vector_arithmetic() {
            return;
        }
        let smol = |position, length| Case {
            heads: 9,
            kv_heads: 3,
            head_dim: 64,
            position,
            length,
            cells: 2048,
        };
        let cases = [
            // SmolLM2: a prompt, a decoding step, a batch that crosses 256 cells, a long step.
            smol(0, 40),
            smol(40, 1),
            smol(250, 9),
            smol(299, 1),
            // Head sizes with a scalar rest in the dot product, and one tinyBLAS refuses (not in fours).
            Case {
                heads: 4,
                kv_heads: 2,
                head_dim: 20,
                position: 3,
                length: 5,
                cells: 256,
            },
            Case {
                heads: 2,
                kv_heads: 1,
                head_dim: 18,
                position: 0,
                length: 3,
                cells: 256,
            },
            Case {
                heads: 2,
                kv_heads: 1,
                head_dim: 18,
                position: 30,
                length: 1,
                cells: 256,
            },
            // A row that ends inside a group of eight.
            Case {
                heads: 2,
                kv_heads: 2,
                head_dim: 8,
                position: 0,
                length: 37,
                cells: 256,
            },
        ];
        for case in cases {
            let label = format!(
                "{} heads / {} kv, dim {}, {} + {}",
                case.heads, case.kv_heads, case.head_dim, case.position, case.length
            );
            let scale = 1.0 / (case.head_dim as f32).sqrt();
            let theirs = case.ggml(scale);
            let (q, k, v) = case.tensors();
            let kq = scores(&q, &k).unwrap();
            assert_same(&format!("{label}: q·kᵀ"), &kq, &theirs.kq, theirs.n_kv);
            let mask = (case.length > 1)
                .then(|| causal_mask(case.length, case.position, &Device::Cpu).unwrap());
            let weights = soft_max(&kq, mask.as_ref(), scale).unwrap();
            assert_same(
                &format!("{label}: softmax"),
                &weights,
                &theirs.weights,
                theirs.n_kv,
            );
            let out = weighted_values(&weights, &v).unwrap();
            assert_same(
                &format!("{label}: weights·v"),
                &out,
                &theirs.out,
                case.head_dim,
            );
            // candle's operations on the same inputs, for the record.
            let candle_kq = candle_scores(&q, &k).unwrap();
            let candle_weights = candle_nn::ops::softmax_last_dim(&match &mask {
                Some(m) => (&kq * f64::from(scale)).unwrap().broadcast_add(m).unwrap(),
                None => (&kq * f64::from(scale)).unwrap(),
            })
            .unwrap();
            let candle_out = candle_values(&weights, &v).unwrap();
            eprintln!(
                "{label}: candle differs in {} q·kᵀ, {} softmax, {} weights·v values of {}, {}, {}",
                differing(&candle_kq, &theirs.kq, theirs.n_kv),
                differing(&candle_weights, &theirs.weights, theirs.n_kv),
                differing(&candle_out, &theirs.out, case.head_dim),
                kq.elem_count(),
                weights.elem_count(),
                out.elem_count()
            );
        }
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let device = Device::Cpu;
        let t = |shape: (usize, usize, usize, usize)| {
            Tensor::zeros(shape, DType::F32, &device).unwrap()
        };
        // 3 query heads over 2 key heads; a wrong head size; a wrong number of keys.
        assert!(scores(&t((1, 3, 2, 8)), &t((1, 2, 5, 8))).is_err());
        assert!(scores(&t((1, 4, 2, 8)), &t((1, 2, 5, 6))).is_err());
        assert!(weighted_values(&t((1, 4, 2, 5)), &t((1, 2, 6, 8))).is_err());
        assert!(weighted_values(&t((1, 3, 2, 5)), &t((1, 2, 5, 8))).is_err());
        let three = Tensor::zeros((2, 5, 8), DType::F32, &device).unwrap();
        assert!(scores(&three, &t((1, 2, 5, 8))).is_err());
        let mask = causal_mask(2, 3, &device).unwrap();
        assert!(
            soft_max(&t((1, 2, 2, 4)), Some(&mask), 1.0).is_err(),
            "mask for 5 keys"
        );
        assert!(soft_max(&t((1, 2, 2, 5)), Some(&mask), 1.0).is_ok());
        let flat = mask.flatten_all().unwrap();
        assert!(
            soft_max(&t((1, 2, 2, 5)), Some(&flat), 1.0).is_err(),
            "mask not 2-D"
        );
    }

    #[test]
    fn results_are_close_to_a_float64_attention() {
        let case = Case {
            heads: 6,
            kv_heads: 2,
            head_dim: 16,
            position: 4,
            length: 3,
            cells: 16,
        };
        let (q, k, v) = case.tensors();
        let scale = 0.25;
        let mask = causal_mask(3, 4, &Device::Cpu).unwrap();
        let out = weighted_values(
            &soft_max(&scores(&q, &k).unwrap(), Some(&mask), scale).unwrap(),
            &v,
        )
        .unwrap();
        let f64s = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
        let (q64, k64, v64) = (f64s(&q), f64s(&k), f64s(&v));
        let repeat = |t: &Tensor| candle_transformers::utils::repeat_kv(t.clone(), 3).unwrap();
        let s = (q64.matmul(&repeat(&k64).t().unwrap()).unwrap() * 0.25).unwrap();
        let s = s
            .broadcast_add(&mask.to_dtype(DType::F64).unwrap())
            .unwrap();
        let w = candle_nn::ops::softmax_last_dim(&s).unwrap();
        let expected = w.matmul(&repeat(&v64).contiguous().unwrap()).unwrap();
        let expected = expected.to_dtype(DType::F32).unwrap();
        let largest = crate::test_util::largest_difference(&out, &expected);
        assert!(largest < 1e-6, "{largest}");
    }
}
