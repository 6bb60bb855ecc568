//! Qwen3-VL's vision tower: a linear patch embedding (the 3-D convolution of stride = kernel), learned
//! positions interpolated bilinearly to the grid, 2-D rotary attention blocks, the 2 × 2 patch merger and the
//! DeepStack mergers that tap chosen blocks.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::rotary_emb::rope;
use candle_nn::{Activation, LayerNorm, LayerNormConfig, Linear, VarBuilder, layer_norm, linear};

use super::config::VisionConfig;

const NORM_EPS: f64 = 1e-6;
const ROPE_THETA: f64 = 10_000.0;

struct Block {
    norm1: LayerNorm,
    norm2: LayerNorm,
    qkv: Linear,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
    act: Activation,
    heads: usize,
}

impl Block {
    fn load(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let norm = LayerNormConfig {
            eps: NORM_EPS,
            ..Default::default()
        };
        let h = cfg.hidden;
        Ok(Block {
            norm1: layer_norm(h, norm, vb.pp("norm1"))?,
            norm2: layer_norm(h, norm, vb.pp("norm2"))?,
            qkv: linear(h, 3 * h, vb.pp("attn.qkv"))?,
            proj: linear(h, h, vb.pp("attn.proj"))?,
            fc1: linear(h, cfg.intermediate, vb.pp("mlp.linear_fc1"))?,
            fc2: linear(cfg.intermediate, h, vb.pp("mlp.linear_fc2"))?,
            act: cfg.act,
            heads: cfg.heads,
        })
    }

    /// `xs` `[N, hidden]`, one image's patches (full attention among them).
    fn forward(&self, xs: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        let (n, hidden) = xs.dims2()?;
        let head_dim = hidden / self.heads;
        let qkv = self
            .qkv
            .forward(&self.norm1.forward(xs)?)?
            .reshape((n, 3, self.heads, head_dim))?
            .permute((1, 2, 0, 3))?; // [3, heads, N, head_dim]
        let part = |i: usize| qkv.get(i).and_then(|t| t.unsqueeze(0)?.contiguous());
        let (q, k, v) = (part(0)?, part(1)?, part(2)?);
        let q = rope(&q, cos, sin)?;
        let k = rope(&k, cos, sin)?;
        let scores = (q.matmul(&k.t()?)? / (head_dim as f64).sqrt())?;
        let attended = candle_nn::ops::softmax_last_dim(&scores)?.matmul(&v)?; // [1, heads, N, hd]
        let attended = attended.squeeze(0)?.transpose(0, 1)?.reshape((n, hidden))?;
        let xs = (xs + self.proj.forward(&attended)?)?;
        let mlp = self.fc2.forward(
            &self
                .fc1
                .forward(&self.norm2.forward(&xs)?)?
                .apply(&self.act)?,
        )?;
        xs + mlp
    }
}

/// The merger: LayerNorm (before the 2 × 2 shuffle, or after it for the DeepStack ones), then two linear
/// layers with an exact GELU between them.
struct Merger {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    postshuffle: bool,
    merged: usize,
}

impl Merger {
    fn load(cfg: &VisionConfig, postshuffle: bool, vb: VarBuilder) -> Result<Self> {
        let merged = cfg.hidden * cfg.merge * cfg.merge;
        let norm = LayerNormConfig {
            eps: NORM_EPS,
            ..Default::default()
        };
        Ok(Merger {
            norm: layer_norm(
                if postshuffle { merged } else { cfg.hidden },
                norm,
                vb.pp("norm"),
            )?,
            fc1: linear(merged, merged, vb.pp("linear_fc1"))?,
            fc2: linear(merged, cfg.out_hidden, vb.pp("linear_fc2"))?,
            postshuffle,
            merged,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let groups = xs.dim(0)? * xs.dim(1)? / self.merged;
        let xs = if self.postshuffle {
            self.norm.forward(&xs.reshape((groups, self.merged))?)?
        } else {
            self.norm.forward(xs)?.reshape((groups, self.merged))?
        };
        self.fc2.forward(&self.fc1.forward(&xs)?.gelu_erf()?)
    }
}

/// One image's encoding: the merged features `[N / merge², text hidden]` and the DeepStack features of the
/// same shape, one per tapped block.
pub(crate) struct Encoded {
    pub(crate) features: Tensor,
    pub(crate) deepstack: Vec<Tensor>,
    /// The merged grid (height, width) in language-model positions.
    pub(crate) merged_grid: (usize, usize),
}

pub(crate) struct VisionTower {
    patch_embed: Linear,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    merger: Merger,
    deepstack: Vec<(usize, Merger)>,
    cfg: VisionConfig,
}

impl VisionTower {
    pub(crate) fn load(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let conv = vb.get(
            (cfg.hidden, cfg.channels, cfg.temporal, cfg.patch, cfg.patch),
            "patch_embed.proj.weight",
        )?;
        let bias = vb.get(cfg.hidden, "patch_embed.proj.bias")?;
        // A convolution whose stride is its kernel over one patch is a linear map of the flattened patch
        // (channel, frame, row, column: the order the processor flattens).
        let patch_embed = Linear::new(conv.reshape((cfg.hidden, cfg.patch_values()))?, Some(bias));
        let pos_embed = vb.get(
            (cfg.grid_side * cfg.grid_side, cfg.hidden),
            "pos_embed.weight",
        )?;
        let blocks = (0..cfg.depth)
            .map(|i| Block::load(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let merger = Merger::load(cfg, false, vb.pp("merger"))?;
        let deepstack = cfg
            .deepstack
            .iter()
            .enumerate()
            .map(|(j, &block)| {
                Merger::load(cfg, true, vb.pp(format!("deepstack_merger_list.{j}")))
                    .map(|m| (block, m))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(VisionTower {
            patch_embed,
            pos_embed,
            blocks,
            merger,
            deepstack,
            cfg: cfg.clone(),
        })
    }

    /// The (row, column) of each patch in the processor's order (merge blocks row-major, the patches inside
    /// a block row-major).
    fn patch_coordinates(&self, gh: usize, gw: usize) -> Vec<(usize, usize)> {
        let m = self.cfg.merge;
        let mut out = Vec::with_capacity(gh * gw);
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for ih in 0..m {
                    for iw in 0..m {
                        out.push((bh * m + ih, bw * m + iw));
                    }
                }
            }
        }
        out
    }

    /// The learned positions for a `gh × gw` grid: the `side × side` table sampled bilinearly at
    /// `linspace(0, side - 1, gh)` × `linspace(0, side - 1, gw)`.
    fn positions(
        &self,
        coords: &[(usize, usize)],
        gh: usize,
        gw: usize,
        device: &Device,
    ) -> Result<Tensor> {
        let side = self.cfg.grid_side;
        let last = (side - 1) as f32;
        let at = |i: usize, n: usize| {
            if n <= 1 {
                0.0
            } else {
                i as f32 * (last / (n - 1) as f32)
            }
        };
        let n = coords.len();
        let mut index = vec![0u32; 4 * n];
        let mut weight = vec![0f32; 4 * n];
        for (k, &(r, c)) in coords.iter().enumerate() {
            let (y, x) = (at(r, gh), at(c, gw));
            let (y0, x0) = (y.floor() as usize, x.floor() as usize);
            let (y1, x1) = ((y0 + 1).min(side - 1), (x0 + 1).min(side - 1));
            let (dy, dx) = (y - y0 as f32, x - x0 as f32);
            let corners = [
                (y0 * side + x0, (1.0 - dy) * (1.0 - dx)),
                (y0 * side + x1, (1.0 - dy) * dx),
                (y1 * side + x0, dy * (1.0 - dx)),
                (y1 * side + x1, dy * dx),
            ];
            for (corner, (i, w)) in corners.into_iter().enumerate() {
                index[corner * n + k] = i as u32;
                weight[corner * n + k] = w;
            }
        }
        let index = Tensor::from_vec(index, 4 * n, device)?;
        let weight = Tensor::from_vec(weight, (4, n, 1), device)?;
        self.pos_embed
            .index_select(&index, 0)?
            .reshape((4, n, self.cfg.hidden))?
            .broadcast_mul(&weight)?
            .sum(0)
    }

    /// The rotary angles' cos and sin `[N, head_dim / 2]`: the row's frequencies, then the column's.
    fn rotary(&self, coords: &[(usize, usize)], device: &Device) -> Result<(Tensor, Tensor)> {
        let dim = self.cfg.head_dim() / 2;
        let inv: Vec<f32> = (0..dim / 2)
            .map(|j| 1.0 / ROPE_THETA.powf((2 * j) as f64 / dim as f64) as f32)
            .collect();
        let mut angles = Vec::with_capacity(coords.len() * dim);
        for &(r, c) in coords {
            angles.extend(inv.iter().map(|f| r as f32 * f));
            angles.extend(inv.iter().map(|f| c as f32 * f));
        }
        let angles = Tensor::from_vec(angles, (coords.len(), dim), device)?;
        Ok((angles.cos()?, angles.sin()?))
    }

    /// Encodes one image's patches `[N, patch values]` with grid `[1, gh, gw]`.
    pub(crate) fn encode(&self, patches: &Tensor, grid: [usize; 3]) -> Result<Encoded> {
        let [t, gh, gw] = grid;
        if t != 1 || gh % self.cfg.merge != 0 || gw % self.cfg.merge != 0 {
            candle_core::bail!("a {t}x{gh}x{gw} grid is not one frame of whole merge blocks");
        }
        let device = patches.device();
        let coords = self.patch_coordinates(gh, gw);
        let mut xs = self
            .patch_embed
            .forward(&patches.to_dtype(DType::F32)?)?
            .add(&self.positions(&coords, gh, gw, device)?)?;
        let (cos, sin) = self.rotary(&coords, device)?;
        let mut deepstack = Vec::with_capacity(self.deepstack.len());
        for (i, block) in self.blocks.iter().enumerate() {
            xs = block.forward(&xs, &cos, &sin)?;
            for (_, merger) in self.deepstack.iter().filter(|(b, _)| *b == i) {
                deepstack.push(merger.forward(&xs)?);
            }
        }
        let features = self.merger.forward(&xs)?;
        Ok(Encoded {
            features,
            deepstack,
            merged_grid: (gh / self.cfg.merge, gw / self.cfg.merge),
        })
    }
}
