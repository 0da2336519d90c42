//! Attention's backward beside its forward, flash-style: three passes that recompute the
//! scores from Q and K instead of storing the Nq x Nk probabilities (8192 x 8192 per head in
//! the stage-1 decoder). The first finds each query's log-sum-exp and `dO . O`, the second
//! streams the keys for dQ, the third streams the queries for dK and dV; the streamed rows go
//! through workgroup memory (GPUs) or, on llvmpipe with subgroups, through the lanes.

use super::View;
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{AttentionShape, Dispatch, DispatchDesc, Engine, GpuTensor, TuneShape};
use crate::kernels::{groups, require, require_len, to_u32};

pub(crate) const BACKWARD_STATS: Kernel = Kernel {
    name: "attention_backward_stats",
    source: concat!(
        include_str!("../../../shaders/attention_backward_stats.wgsl"),
        include_str!("../../../shaders/attention_backward_common.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<BackwardParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const BACKWARD_DQ: Kernel = Kernel {
    name: "attention_backward_dq",
    source: concat!(
        include_str!("../../../shaders/attention_backward_dq.wgsl"),
        include_str!("../../../shaders/attention_backward_common.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<BackwardParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const BACKWARD_DKDV: Kernel = Kernel {
    name: "attention_backward_dkdv",
    source: concat!(
        include_str!("../../../shaders/attention_backward_dkdv.wgsl"),
        include_str!("../../../shaders/attention_backward_common.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<BackwardParams>(),
    host: &[],
    spec: &[],
};

const WG: usize = 64;
/// Widest head the passes hold in registers (ViT-L's heads are 64 wide).
const MAX_HEAD_DIM: usize = 64;
/// Longest stream of keys or queries one loop may walk on every adapter.
const MAX_STREAM: usize = 65535;

/// The backward of `o = softmax(q kᵀ / sqrt(head_dim)) v` per head for `batch` problems, each
/// tensor a [`View`] (floats) as the forward's.
#[derive(Copy, Clone, Debug)]
pub struct AttentionBackward {
    /// Query rows per problem.
    pub nq: usize,
    /// Key and value rows per problem.
    pub nk: usize,
    /// Heads.
    pub heads: usize,
    /// Channels per head, a multiple of 4 up to 64.
    pub head_dim: usize,
    /// Independent problems.
    pub batch: usize,
    /// The forward's queries.
    pub q: View,
    /// The forward's keys.
    pub k: View,
    /// The forward's values.
    pub v: View,
    /// The forward's output.
    pub o: View,
    /// The output's gradient.
    pub d_o: View,
    /// Where the queries' gradient goes.
    pub d_q: View,
    /// Where the keys' gradient goes.
    pub d_k: View,
    /// Where the values' gradient goes.
    pub d_v: View,
}

/// The tensors of an [`AttentionBackward`] (a tensor may hold several views: a packed QKV
/// buffer and its packed gradient).
#[derive(Copy, Clone)]
pub struct AttentionBackwardIo<'a> {
    /// Queries.
    pub q: &'a GpuTensor,
    /// Keys.
    pub k: &'a GpuTensor,
    /// Values.
    pub v: &'a GpuTensor,
    /// The forward's output.
    pub o: &'a GpuTensor,
    /// The output's gradient.
    pub d_o: &'a GpuTensor,
    /// Scratch: `[batch, heads, nq]` pairs (log-sum-exp, `dO . O`).
    pub stats: &'a GpuTensor,
    /// Receives dQ.
    pub d_q: &'a GpuTensor,
    /// Receives dK.
    pub d_k: &'a GpuTensor,
    /// Receives dV.
    pub d_v: &'a GpuTensor,
}

impl AttentionBackward {
    /// Packed `[rows, heads * head_dim]` operands, one set per problem.
    pub fn packed(nq: usize, nk: usize, heads: usize, head_dim: usize, batch: usize) -> Self {
        let width = heads * head_dim;
        let rows = |n: usize| View::rows(width).batched(n * width);
        Self {
            nq,
            nk,
            heads,
            head_dim,
            batch,
            q: rows(nq),
            k: rows(nk),
            v: rows(nk),
            o: rows(nq),
            d_o: rows(nq),
            d_q: rows(nq),
            d_k: rows(nk),
            d_v: rows(nk),
        }
    }

    /// Rows (queries, or keys in the last pass) each invocation owns on `engine`: on llvmpipe,
    /// where the streamed rows reach every lane through subgroup broadcasts, each broadcast
    /// then serves several rows, as the forward's queries share a key fetch; elsewhere one
    /// (not measured on a GPU).
    pub fn rows_per_invocation(engine: &Engine, head_dim: usize) -> usize {
        match (engine.tuning().subgroup_operands > 0, head_dim > 32) {
            (false, _) => 1,
            (true, false) => 4,
            (true, true) => 2,
        }
    }

    /// The row counts the tuner times for `shape` on `engine`: the rules' choice first.
    pub fn candidates(engine: &Engine, shape: &AttentionShape) -> Vec<usize> {
        let rules = Self::rows_per_invocation(engine, shape.head_dim);
        let mut list = vec![rules];
        list.extend([1, 2, 4].into_iter().filter(|&r| r != rules));
        list
    }

    /// The problem's shape as the tuner keys it.
    pub fn tune_shape(&self) -> AttentionShape {
        AttentionShape {
            nq: self.nq,
            nk: self.nk,
            heads: self.heads,
            head_dim: self.head_dim,
            batch: self.batch,
        }
    }

    /// Rows per invocation: the engine's measured choice for this shape where it has one among
    /// today's candidates, else the rules'.
    pub fn effective_rows(&self, engine: &Engine) -> usize {
        let shape = self.tune_shape();
        engine
            .autotune()
            .and_then(|table| table.choice(&TuneShape::AttentionBackward(shape)))
            .map(|choice| choice[0] as usize)
            .filter(|rows| Self::candidates(engine, &shape).contains(rows))
            .unwrap_or_else(|| Self::rows_per_invocation(engine, self.head_dim))
    }

    /// Checks the views against their tensors and records the three passes.
    pub fn build(&self, engine: &Engine, io: AttentionBackwardIo<'_>) -> Result<[Dispatch; 3]> {
        self.build_owning(engine, io, self.effective_rows(engine))
    }

    /// [`AttentionBackward::build`] with `rows` rows (1 to 8) to an invocation.
    pub fn build_owning(
        &self,
        engine: &Engine,
        io: AttentionBackwardIo<'_>,
        rows: usize,
    ) -> Result<[Dispatch; 3]> {
        let what = "attention backward";
        require((1..=8).contains(&rows), what, || {
            format!("{rows} rows to an invocation: 1 to 8")
        })?;
        let (nq, nk, heads, hd, batch) = (self.nq, self.nk, self.heads, self.head_dim, self.batch);
        require(nq > 0 && nk > 0 && heads > 0 && batch > 0, what, || {
            format!("empty problem {batch}x{heads}x{nq}x{nk}")
        })?;
        // Each pass streams one side in a single loop, and llvmpipe ends a loop statement
        // after 65535 iterations in all.
        require(nq <= MAX_STREAM && nk <= MAX_STREAM, what, || {
            format!("{nq} queries and {nk} keys: at most {MAX_STREAM} each")
        })?;
        require(
            hd.is_multiple_of(4) && hd > 0 && hd <= MAX_HEAD_DIM,
            what,
            || format!("head width {hd} must be a multiple of 4 up to {MAX_HEAD_DIM}"),
        )?;
        let views = [
            ("attention backward q", self.q, io.q, nq),
            ("attention backward k", self.k, io.k, nk),
            ("attention backward v", self.v, io.v, nk),
            ("attention backward o", self.o, io.o, nq),
            ("attention backward dO", self.d_o, io.d_o, nq),
            ("attention backward dQ", self.d_q, io.d_q, nq),
            ("attention backward dK", self.d_k, io.d_k, nk),
            ("attention backward dV", self.d_v, io.d_v, nk),
        ];
        let mut params = [ViewParams::default(); 8];
        for (i, (name, view, tensor, rows)) in views.iter().enumerate() {
            require(
                view.stride.is_multiple_of(4)
                    && view.offset.is_multiple_of(4)
                    && view.batch_stride.is_multiple_of(4)
                    && view.stride >= heads * hd,
                name,
                || {
                    format!(
                        "view {view:?} must be vec4-aligned rows of {} floats",
                        heads * hd
                    )
                },
            )?;
            let last = view.offset
                + (batch - 1) * view.batch_stride
                + (rows - 1) * view.stride
                + heads * hd;
            require_len(name, tensor, last)?;
            params[i] = ViewParams {
                offset: to_u32(name, view.offset / 4)?,
                row: to_u32(name, view.stride / 4)?,
                batch: to_u32(name, view.batch_stride / 4)?,
                _pad: 0,
            };
        }
        require_len("attention backward stats", io.stats, 2 * batch * heads * nq)?;
        let p = BackwardParams {
            nq: to_u32(what, nq)?,
            nk: to_u32(what, nk)?,
            heads: to_u32(what, heads)?,
            scale: 1.0 / (hd as f32).sqrt(),
            q: params[0],
            k: params[1],
            v: params[2],
            o: params[3],
            d_o: params[4],
            d_q: params[5],
            d_k: params[6],
            d_v: params[7],
        };
        let hd4 = to_u32(what, hd / 4)?;
        // A workgroup's two tiles of rows (HD4 vec4s a row) and their statistics stay within
        // the portable 16 KB of workgroup memory: 64 rows up to 16-wide heads, then 32, then 16.
        let wg = match hd {
            0..=16 => WG,
            17..=32 => WG / 2,
            _ => WG / 4,
        };
        let grid = |owned: usize| -> Result<[u32; 3]> {
            Ok([
                groups(what, owned, wg * rows)?,
                to_u32(what, heads)?,
                to_u32(what, batch)?,
            ])
        };
        let flops = (batch * heads * nq * nk * hd) as f64;
        // llvmpipe with subgroups: the rows stream through the subgroup's lanes instead of
        // workgroup memory, a subgroup's worth per step.
        let lanes = engine.tuning().subgroup_operands;
        let base = Spec::new()
            .with("HD4", hd4)
            .with("WG", wg as u32)
            .with("RB", to_u32(what, rows)?);
        let shared = lanes > 0 && (wg as u32).is_multiple_of(lanes);
        // Whether a pass's stream of `n` rows fills whole steps of the subgroup's lanes.
        let spec_for = |n: usize| {
            if !shared {
                return base.clone();
            }
            let whole = engine.tuning().compiled_flags && n.is_multiple_of(lanes as usize);
            base.clone()
                .with("SHARED", true)
                .with("TK", lanes)
                .with("WHOLE", whole)
        };
        let pass = |kernel: &'static Kernel, tensors: &[&GpuTensor], rows, streamed, flops| {
            engine.dispatch(DispatchDesc {
                kernel,
                spec: spec_for(streamed),
                params: bytemuck::bytes_of(&p),
                tensors,
                groups: grid(rows)?,
                flops,
            })
        };
        Ok([
            pass(
                &BACKWARD_STATS,
                &[io.q, io.k, io.o, io.d_o, io.stats],
                nq,
                nk,
                2.0 * flops,
            )?,
            pass(
                &BACKWARD_DQ,
                &[io.q, io.k, io.v, io.d_o, io.stats, io.d_q],
                nq,
                nk,
                6.0 * flops,
            )?,
            pass(
                &BACKWARD_DKDV,
                &[io.q, io.k, io.v, io.d_o, io.stats, io.d_k, io.d_v],
                nk,
                nq,
                8.0 * flops,
            )?,
        ])
    }
}

uniform! {
    /// A view in vec4s, as the shaders' `View`.
    #[derive(Default)]
    struct ViewParams {
        offset: u32,
        row: u32,
        batch: u32,
        _pad: u32,
    }
}

uniform! {
    struct BackwardParams {
        nq: u32,
        nk: u32,
        heads: u32,
        scale: f32,
        q: ViewParams,
        k: ViewParams,
        v: ViewParams,
        o: ViewParams,
        d_o: ViewParams,
        d_q: ViewParams,
        d_k: ViewParams,
        d_v: ViewParams,
    }
}
