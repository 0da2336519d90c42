//! ViT-L/16 as DriveSuprim builds it (DINOv2's layout under `_backbone.image_encoder.pretrained`):
//! a 16x16 / stride-16 patch conv, a class token, the positional table resized to the patch
//! grid at load, pre-norm blocks (LayerNorm eps 1e-6, heads of 64, LayerScale, an exact-GELU
//! MLP), a final norm; the class token is dropped by the pool that follows. Width, depth and
//! patch size come from the weight file.
//!
//! LayerScale multiplies a branch's output, so it is folded into the branch's last Linear at
//! load: `gamma * (W x + b) = (gamma W) x + gamma b`.

use super::conv_bn::{ConvBn, ConvLowering, FoldedConv};
use super::pos_embed;
use super::FeatureMap;
use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::attention::{Attention, AttentionIo, View};
use crate::kernels::layernorm::{LayerNorm, LayerNormIo};
use crate::kernels::tokens::{Tokens, TokensIo};
use crate::model::layers::{Linear, Norm};
use crate::model::weights::Loader;
use crate::Size;

const PREFIX: &str = "_backbone.image_encoder.pretrained";
const EPS: f32 = 1e-6;
/// DINOv2's heads are 64 wide at every model size.
const HEAD_DIM: usize = 64;

struct Block {
    norm1: Norm,
    qkv: Linear,
    proj: Linear,
    norm2: Norm,
    fc1: Linear,
    fc2: Linear,
}

/// The ViT under `_backbone.image_encoder.pretrained`, with its positional table fixed at load
/// to the configured input's patch grid.
pub struct Vit {
    patch_embed: ConvBn,
    patch: usize,
    cls: GpuTensor,
    /// The positional table for the configured input's patch grid, `[1 + patches, dim]`.
    pos: GpuTensor,
    grid: Size,
    blocks: Vec<Block>,
    norm: Norm,
    /// Embedding width, which is also the feature map's channel count.
    pub dim: usize,
    heads: usize,
}

/// A Linear whose output is scaled per channel by the LayerScale `gamma`.
fn scaled_linear(
    l: &Loader<'_>,
    prefix: &str,
    gamma: &[f32],
    (out, inp): (usize, usize),
) -> Result<Linear> {
    let mut w = l.take(&format!("{prefix}.weight"), &[out, inp])?;
    let mut b = l.take(&format!("{prefix}.bias"), &[out])?;
    for (o, (row, bias)) in w.chunks_exact_mut(inp).zip(&mut b).enumerate() {
        row.iter_mut().for_each(|v| *v *= gamma[o]);
        *bias *= gamma[o];
    }
    Linear::from_data(l, prefix, &w, Some(&b), out, inp)
}

impl Block {
    fn load(l: &Loader<'_>, p: &str, dim: usize) -> Result<Self> {
        let hidden = l
            .file
            .shape(&format!("{p}.mlp.fc1.weight"))?
            .first()
            .copied()
            .unwrap_or(0);
        let ls1 = l.take(&format!("{p}.ls1.gamma"), &[dim])?;
        let ls2 = l.take(&format!("{p}.ls2.gamma"), &[dim])?;
        Ok(Self {
            norm1: Norm::load(l, &format!("{p}.norm1"), dim)?,
            qkv: Linear::load(l, &format!("{p}.attn.qkv"), 3 * dim, dim, true)?,
            proj: scaled_linear(l, &format!("{p}.attn.proj"), &ls1, (dim, dim))?,
            norm2: Norm::load(l, &format!("{p}.norm2"), dim)?,
            fc1: Linear::load(l, &format!("{p}.mlp.fc1"), hidden, dim, true)?,
            fc2: scaled_linear(l, &format!("{p}.mlp.fc2"), &ls2, (dim, hidden))?,
        })
    }
}

impl Vit {
    /// Loads the transformer for `input`-sized images: the positional table is resized to
    /// their patch grid here.
    pub fn load(l: &Loader<'_>, input: Size) -> Result<Self> {
        let proj = format!("{PREFIX}.patch_embed.proj");
        let shape = l.file.shape(&format!("{proj}.weight"))?;
        let (dim, patch) = match shape[..] {
            [d, 3, p, q] if p == q && p > 0 => (d, p),
            _ => {
                return Err(Error::Tensor {
                    name: format!("{proj}.weight"),
                    detail: format!("shape {shape:?}, expected [dim, 3, patch, patch]"),
                })
            }
        };
        if dim % HEAD_DIM != 0 {
            return Err(Error::Tensor {
                name: format!("{proj}.weight"),
                detail: format!("width {dim} is not a whole number of {HEAD_DIM}-wide heads"),
            });
        }
        if !input.width.is_multiple_of(patch) || !input.height.is_multiple_of(patch) {
            return Err(Error::Weights {
                path: l.file.path().to_path_buf(),
                detail: format!(
                    "image size {input} is not a whole number of {patch}x{patch} patches"
                ),
            });
        }
        let grid = Size::new(input.width / patch, input.height / patch);
        let w = l.take(&format!("{proj}.weight"), &shape)?;
        let b = l.take(&format!("{proj}.bias"), &[dim])?;
        let conv = FoldedConv {
            weight: w,
            bias: b,
            out_c: dim,
            in_c: 3,
            kernel: patch,
        };
        let patch_embed =
            ConvBn::from_folded(l, &proj, conv, (patch, 0), (input, ConvLowering::Fastest))?;
        let cls = l.take(&format!("{PREFIX}.cls_token"), &[1, 1, dim])?;
        let pos_name = format!("{PREFIX}.pos_embed");
        let pos_shape = l.file.shape(&pos_name)?;
        let side = match pos_shape[..] {
            [1, rows, d] if d == dim => pos_embed::grid_side(rows),
            _ => None,
        }
        .ok_or_else(|| Error::Tensor {
            name: pos_name.clone(),
            detail: format!("shape {pos_shape:?}, expected [1, 1 + side * side, {dim}]"),
        })?;
        let table = l.take(&pos_name, &pos_shape)?;
        let pos = pos_embed::resize(&table, side, dim, (grid.height, grid.width));
        // In the state_dict, never used by the forward pass (masked training only).
        l.take(&format!("{PREFIX}.mask_token"), &[1, dim])?;
        let depth = (0..)
            .take_while(|i| {
                l.file
                    .contains(&format!("{PREFIX}.blocks.{i}.norm1.weight"))
            })
            .count();
        let blocks = (0..depth)
            .map(|i| Block::load(l, &format!("{PREFIX}.blocks.{i}"), dim))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_embed,
            patch,
            cls: l.f32("cls_token", &cls, &[dim])?,
            pos: l.f32("pos_embed", &pos, &[1 + grid.pixels(), dim])?,
            grid,
            blocks,
            norm: Norm::load(l, &format!("{PREFIX}.norm"), dim)?,
            dim,
            heads: dim / HEAD_DIM,
        })
    }

    /// Width, depth, heads, patch size and patch grid, on one line.
    pub fn summary(&self) -> String {
        format!(
            "width {}, {} blocks, {} heads of {HEAD_DIM}, {}x{} patches, a {} patch grid",
            self.dim,
            self.blocks.len(),
            self.heads,
            self.patch,
            self.patch,
            self.grid
        )
    }

    /// The patch grid of an `input`-sized image.
    pub fn output_size(&self, input: Size) -> Size {
        Size::new(input.width / self.patch, input.height / self.patch)
    }

    fn norm(
        &self,
        rows: usize,
        x: &GpuTensor,
        norm: &Norm,
        out: &GpuTensor,
        engine: &Engine,
    ) -> Result<Dispatch> {
        LayerNorm::new(rows, self.dim, EPS).build(
            engine,
            LayerNormIo {
                x,
                y: None,
                gamma: &norm.gamma,
                beta: &norm.beta,
                out,
            },
        )
    }

    /// The dispatches from `input` (`[batch, h, w, 4]`, RGB in [0, 1]) to the normed tokens;
    /// the map is the patch tokens, after each image's class token.
    pub fn build(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        (batch, size): (usize, Size),
        input: &GpuTensor,
    ) -> Result<(Vec<Dispatch>, FeatureMap)> {
        if self.output_size(size) != self.grid {
            return Err(Error::shape(
                "vit",
                format!(
                    "the positional table was resized for a {} patch grid, not {size}",
                    self.grid
                ),
            ));
        }
        let (d, patches) = (self.dim, self.grid.pixels());
        let n = patches + 1;
        let rows = batch * n;
        let mut work = Vec::new();
        let (embed, patch_rows) = self.patch_embed.run(
            engine,
            arena,
            (batch, size),
            (input, None),
            ("patch embedding", false),
        )?;
        work.extend(embed);
        let mut x = arena.tensor("vit tokens", &[rows, d]);
        work.push(
            Tokens {
                batch,
                patches,
                width: d,
            }
            .build(
                engine,
                TokensIo {
                    patches: &patch_rows,
                    cls: &self.cls,
                    pos: &self.pos,
                    tokens: &x,
                },
            )?,
        );
        let qkv_rows = View::rows(3 * d).batched(n * 3 * d);
        let attention = Attention::new(n, n, self.heads, HEAD_DIM)
            .batched(batch)
            .views(
                qkv_rows,
                qkv_rows.at(d),
                qkv_rows.at(2 * d),
                View::rows(d).batched(n * d),
            );
        for b in &self.blocks {
            let h = arena.tensor("vit normed", &[rows, d]);
            let qkv = arena.tensor("vit qkv", &[rows, 3 * d]);
            let o = arena.tensor("vit attention", &[rows, d]);
            let x1 = arena.tensor("vit tokens", &[rows, d]);
            let h2 = arena.tensor("vit normed", &[rows, d]);
            let f = arena.tensor("vit mlp hidden", &[rows, b.fc1.out_features]);
            let x2 = arena.tensor("vit tokens", &[rows, d]);
            let attention_steps = [
                self.norm(rows, &x, &b.norm1, &h, engine)?,
                b.qkv.apply(engine, rows, &h, &qkv, false)?,
                attention.build(
                    engine,
                    AttentionIo {
                        q: &qkv,
                        k: &qkv,
                        v: &qkv,
                        o: &o,
                    },
                )?,
                b.proj
                    .product(rows)
                    .build(engine, b.proj.io(&o, &x1).addend(&x))?,
            ];
            let mlp_steps = [
                self.norm(rows, &x1, &b.norm2, &h2, engine)?,
                b.fc1
                    .product(rows)
                    .gelu(true)
                    .build(engine, b.fc1.io(&h2, &f))?,
                b.fc2
                    .product(rows)
                    .build(engine, b.fc2.io(&f, &x2).addend(&x1))?,
            ];
            work.extend(attention_steps.into_iter().map(|s| s.in_part("attention")));
            work.extend(mlp_steps.into_iter().map(|s| s.in_part("mlp")));
            x = x2;
        }
        let normed = arena.tensor("vit output", &[rows, d]);
        work.push(self.norm(rows, &x, &self.norm, &normed, engine)?);
        let map = FeatureMap {
            tensor: normed,
            size: self.grid,
            channels: d,
            offset: d,
            image_stride: n * d,
        };
        Ok((work, map))
    }
}
