//! A ViT's token rows: the class token and the patch embeddings, plus the positional table.

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "tokens",
    source: include_str!("../../shaders/tokens.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};
const WG: usize = 64;

/// `batch` images of `patches` patch rows of `width` channels (a multiple of 4).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Tokens {
    /// Images.
    pub batch: usize,
    /// Patch rows per image (the token rows less the class token).
    pub patches: usize,
    /// Floats per row, a positive multiple of 4.
    pub width: usize,
}

/// `patches` `[batch, patches, width]`, `cls` `[width]`, `pos` `[patches + 1, width]`; `tokens`
/// gets `[batch, patches + 1, width]`: the class token first.
#[derive(Copy, Clone)]
pub struct TokensIo<'a> {
    /// The patch embeddings.
    pub patches: &'a GpuTensor,
    /// The learned class token.
    pub cls: &'a GpuTensor,
    /// The positional table, row 0 for the class token.
    pub pos: &'a GpuTensor,
    /// Receives the token rows, each plus its positional row.
    pub tokens: &'a GpuTensor,
}

impl Tokens {
    /// Token rows per image: the patches plus the class token.
    pub fn rows(&self) -> usize {
        self.patches + 1
    }

    /// Checks the sizes and records the dispatch writing every image's token rows.
    pub fn build(&self, engine: &Engine, io: TokensIo<'_>) -> Result<Dispatch> {
        let what = "tokens";
        require(self.width.is_multiple_of(4) && self.width > 0, what, || {
            format!("width {} must be a positive multiple of 4", self.width)
        })?;
        require(self.batch > 0 && self.patches > 0, what, || {
            "no patches".into()
        })?;
        let w = self.width;
        require_len("token patches", io.patches, self.batch * self.patches * w)?;
        require_len("class token", io.cls, w)?;
        require_len("positional table", io.pos, self.rows() * w)?;
        let total = self.batch * self.rows() * w;
        require_len("tokens", io.tokens, total)?;
        let params = Params {
            rows: to_u32(what, self.rows())?,
            c4: to_u32(what, w / 4)?,
            batch: to_u32(what, self.batch)?,
            _pad: 0,
        };
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.patches, io.cls, io.pos, io.tokens],
            groups: grid_2d(groups(what, total / 4, WG)?),
            flops: total as f64,
        })
    }
}

uniform! {
    struct Params {
        rows: u32,
        c4: u32,
        batch: u32,
        _pad: u32,
    }
}
