//! `C = A·Wᵀ (+bias)(ReLU or GELU)` and `C = A·B`: every Linear layer, the fused head GEMMs and 1×1 convs.

use super::{bit, groups, require, require_len, storage_bindable, to_u32, with_flags};
use crate::error::Result;
use crate::gpu::{Dispatch, DispatchDesc, Engine, GemmShape, GpuTensor, TuneShape};

mod backward;
mod candidates;
mod kernels;
mod split;
mod tiles;
pub(crate) use backward::{
    transpose, ADD_INTO, BIAS_GRAD, BIAS_GRAD_PARTIALS, RELU_BACKWARD, TRANSPOSE, WEIGHT_GRAD,
};
pub use backward::{BiasGrad, ReluBackward, WeightGrad, WeightGradScratch, GEMM_ROWS};
use kernels::{flag, Params};
pub(crate) use kernels::{
    LINEAR, MATMUL_STAGED, MATMUL_STAGED_PARTIALS, MATMUL_STAGED_SPLIT, MATMUL_TEX,
    MATMUL_TEX_PARTIALS, MATMUL_TEX_SG, MATMUL_TEX_SG_PARTIALS, MATMUL_TEX_SG_SPLIT,
    MATMUL_TEX_SG_TO_TEXTURE, MATMUL_TEX_SPLIT, MATMUL_TEX_TO_TEXTURE, SCALAR,
};
pub use tiles::{Staging, Tiles};

/// Layout of the second operand.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum BLayout {
    /// `[N, K]`, PyTorch's Linear weight: `C = A·Bᵀ`.
    Transposed,
    /// `[K, N]`: `C = A·B`, both operands read through texture mirrors (the fast path; the
    /// model stores its Linear weights this way).
    RowMajor,
}

/// The partial sums a GEMM with [`MatmulIo::row_partials`] writes: `stride` per row of C, each
/// summing `columns` consecutive columns (partial `t` covers columns `t * columns ..`).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct RowPartials {
    /// Partials per row of C: one per `columns`-wide column tile, N rounded up to whole workgroups.
    pub stride: usize,
    /// Columns of C that each partial sums (the tile width `tn`).
    pub columns: usize,
}

/// Shape and epilogue of one product. Strides and offsets are in elements.
#[derive(Copy, Clone, Debug)]
pub struct Matmul {
    /// Rows of A and C in each problem.
    pub m: usize,
    /// Columns of C: rows of a `Transposed` B, columns of a `RowMajor` one.
    pub n: usize,
    /// Length of the reduction: columns of A.
    pub k: usize,
    /// Whether B is stored `[N, K]` or `[K, N]`.
    pub b_layout: BLayout,
    /// Row stride of a `RowMajor` B (defaults to N; a multiple of 4 enables the texture kernel
    /// for any N, with B's rows zero-padded).
    pub b_stride: usize,
    /// ReLU on the outputs, after bias and addend.
    pub relu: bool,
    /// PyTorch's exact GELU on the outputs (after bias and addend); the texture kernel only.
    pub gelu: bool,
    /// Row stride of A (defaults to K) and where A starts.
    pub a_stride: usize,
    /// Element where A's first row starts.
    pub a_offset: usize,
    /// Row stride of C (defaults to N) and where C starts.
    pub c_stride: usize,
    /// Element where C's first row starts.
    pub c_offset: usize,
    /// Independent products along the grid's z axis, with per-problem strides (the addend's:
    /// 0 shares one addend across problems).
    pub batch: usize,
    /// Elements between the A operands of consecutive problems (0 shares one A).
    pub a_batch: usize,
    /// Elements between the B operands of consecutive problems (0 shares one B, e.g. a weight).
    pub b_batch: usize,
    /// Elements between the outputs of consecutive problems.
    pub c_batch: usize,
    /// Elements between the addends of consecutive problems (0 shares one addend).
    pub addend_batch: usize,
    /// Tiling to run with; `None` takes the choice of [`Tiles::for_problem`].
    pub tiles: Option<Tiles>,
    /// Register or workgroup-memory kernel; `Auto` follows the engine's tuning.
    pub staging: Staging,
    /// Where the second and third parts of an A split along K start (see [`Matmul::split_a`]).
    pub a_split: Option<[usize; 2]>,
}

/// The tensors of one product. `addend` (C's row layout) is added before the ReLU;
/// `row_partials` asks for per-row partial dot products of the finished outputs (see
/// [`Matmul::row_partials`]).
#[derive(Copy, Clone)]
pub struct MatmulIo<'a> {
    /// Left operand: M rows of K elements per problem, placed as [`Matmul::a_view`] says.
    pub a: &'a GpuTensor,
    /// Right operand (usually a weight), stored as `Matmul::b_layout` says.
    pub b: &'a GpuTensor,
    /// Output, element `(row, col)` of a problem at `c_offset + row * c_stride + col`.
    pub c: &'a GpuTensor,
    /// Optional `[N]` bias added to every row of C.
    pub bias: Option<&'a GpuTensor>,
    /// Optional tensor in C's row layout (a residual) added after the bias.
    pub addend: Option<&'a GpuTensor>,
    /// Optional per-row partial dot products for a following N -> 1 layer.
    pub row_partials: Option<RowPartialsIo<'a>>,
    /// Leave C unwritten (see [`MatmulIo::partials_only`]).
    pub discard_c: bool,
    /// The second and third parts of a split A (see [`Matmul::split_a`]).
    pub a_rest: Option<[&'a GpuTensor; 2]>,
}

/// `weight` (`[N]`): the following N -> 1 layer's weight; `out`: `[batch * M, stride]` partials.
#[derive(Copy, Clone)]
pub struct RowPartialsIo<'a> {
    /// `[N]` weight of the following N -> 1 layer, dotted with each finished row of C.
    pub weight: &'a GpuTensor,
    /// `[batch * M, stride]` partials, laid out as `Matmul::row_partials` reports.
    pub out: &'a GpuTensor,
}

impl<'a> MatmulIo<'a> {
    /// A plain product writing `c`: no bias, addend or row partials.
    pub fn new(a: &'a GpuTensor, b: &'a GpuTensor, c: &'a GpuTensor) -> Self {
        Self {
            a,
            b,
            c,
            bias: None,
            addend: None,
            row_partials: None,
            discard_c: false,
            a_rest: None,
        }
    }

    /// Sets (or, with `None`, clears) the `[N]` bias.
    pub fn bias(mut self, bias: Option<&'a GpuTensor>) -> Self {
        self.bias = bias;
        self
    }

    /// Adds `addend`, in C's row layout, to the outputs before the activation.
    pub fn addend(mut self, addend: &'a GpuTensor) -> Self {
        self.addend = Some(addend);
        self
    }

    /// Also writes each row's partial dot products with `weight` into `out` (texture kernel only).
    pub fn row_partials(mut self, weight: &'a GpuTensor, out: &'a GpuTensor) -> Self {
        self.row_partials = Some(RowPartialsIo { weight, out });
        self
    }

    /// Writes only the row partials: C is neither stored nor checked, for a layer whose only
    /// reader is the following N -> 1 layer (the heads' hidden layers).
    pub fn partials_only(mut self, weight: &'a GpuTensor, out: &'a GpuTensor) -> Self {
        self.row_partials = Some(RowPartialsIo { weight, out });
        self.discard_c = true;
        self
    }
}

impl Matmul {
    /// An `m x n x k` product with a `Transposed` B, packed rows, one problem and no activation.
    pub fn new(m: usize, n: usize, k: usize) -> Self {
        Self {
            m,
            n,
            k,
            b_layout: BLayout::Transposed,
            b_stride: n,
            relu: false,
            gelu: false,
            a_stride: k,
            a_offset: 0,
            c_stride: n,
            c_offset: 0,
            batch: 1,
            a_batch: 0,
            b_batch: 0,
            c_batch: 0,
            addend_batch: 0,
            tiles: None,
            staging: Staging::Auto,
            a_split: None,
        }
    }

    /// Sets the row stride, in elements, of a `RowMajor` B.
    pub fn b_stride(mut self, stride: usize) -> Self {
        self.b_stride = stride;
        self
    }

    /// Turns the ReLU epilogue on or off.
    pub fn relu(mut self, on: bool) -> Self {
        self.relu = on;
        self
    }

    /// Turns the exact GELU epilogue on or off (texture kernel only, exclusive with ReLU).
    pub fn gelu(mut self, on: bool) -> Self {
        self.gelu = on;
        self
    }

    /// Sets how B is stored.
    pub fn b_layout(mut self, layout: BLayout) -> Self {
        self.b_layout = layout;
        self
    }

    /// Reads A as rows `stride` elements apart, starting at element `offset`.
    pub fn a_view(mut self, stride: usize, offset: usize) -> Self {
        self.a_stride = stride;
        self.a_offset = offset;
        self
    }

    /// Writes C as rows `stride` elements apart, starting at element `offset`.
    pub fn c_view(mut self, stride: usize, offset: usize) -> Self {
        self.c_stride = stride;
        self.c_offset = offset;
        self
    }

    /// Runs `batch` problems; A, B and C advance by the given element strides per problem.
    pub fn batched(mut self, batch: usize, a_batch: usize, b_batch: usize, c_batch: usize) -> Self {
        self.batch = batch;
        self.a_batch = a_batch;
        self.b_batch = b_batch;
        self.c_batch = c_batch;
        self
    }

    /// Sets the elements between consecutive problems' addends (0 shares one).
    pub fn addend_batch(mut self, stride: usize) -> Self {
        self.addend_batch = stride;
        self
    }

    /// Overrides the tile policy of [`Tiles::for_problem`].
    pub fn with_tiles(mut self, tiles: Tiles) -> Self {
        self.tiles = Some(tiles);
        self
    }

    /// Overrides the engine's choice between register and workgroup-memory tiles.
    pub fn with_staging(mut self, staging: Staging) -> Self {
        self.staging = staging;
        self
    }

    /// The staging this product runs with for `io`: `Auto` resolved by the engine's tuning
    /// (register tiles whenever the staged kernel cannot take the operands), or the one set,
    /// which must be possible.
    pub fn effective_staging(&self, engine: &Engine, io: &MatmulIo<'_>) -> Result<Staging> {
        let tuning = engine.tuning();
        let a_parts = std::iter::once(io.a).chain(io.a_rest.into_iter().flatten());
        let possible = self.vectorised()
            && self.b_layout == BLayout::RowMajor
            && storage_bindable(engine, &a_parts.collect::<Vec<_>>());
        let tiles = self.effective_tiles(engine);
        match self.staging {
            Staging::Auto if tuning.workgroup_memory && possible => Ok(Staging::Workgroup {
                bk4: Staging::depth_for(tiles),
                f16: tuning.f16_arithmetic && io.b.allows_f16_arithmetic(),
            }),
            Staging::Auto | Staging::Registers => Ok(Staging::Registers),
            Staging::Workgroup { bk4, f16 } => {
                require(possible, "matmul", || {
                    "workgroup staging needs vec4-aligned A and K, a row-major B and A in a storage buffer within the binding limit".into()
                })?;
                require(bk4 > 0, "matmul", || {
                    "staging depth must be positive".into()
                })?;
                require(
                    !f16 || engine.features().contains(wgpu::Features::SHADER_F16),
                    "matmul",
                    || "f16 staging needs the SHADER_F16 feature".into(),
                )?;
                Ok(self.staging)
            }
        }
    }

    /// Floating-point operations of the whole batch: `2·M·N·K` per problem.
    pub fn flops(&self) -> f64 {
        2.0 * self.m as f64 * self.n as f64 * self.k as f64 * self.batch as f64
    }

    /// Whether the vec4 kernels apply; otherwise the scalar kernel runs.
    fn vectorised(&self) -> bool {
        let n_ok = self.b_layout == BLayout::Transposed || self.b_stride.is_multiple_of(4);
        self.k.is_multiple_of(4)
            && self.a_stride.is_multiple_of(4)
            && self.a_offset.is_multiple_of(4)
            && self.a_batch.is_multiple_of(4)
            && self.b_batch.is_multiple_of(4)
            && n_ok
    }

    /// Where row partials go: `None` unless the texture kernel runs.
    pub fn row_partials(&self, engine: &Engine) -> Option<RowPartials> {
        if !self.vectorised() || self.b_layout != BLayout::RowMajor {
            return None;
        }
        let tiles = self.effective_tiles(engine);
        let per_group = (tiles.tn * tiles.wg_x) as usize;
        Some(RowPartials {
            stride: self.n.div_ceil(per_group) * tiles.wg_x as usize,
            columns: tiles.tn as usize,
        })
    }

    /// The tiles the product runs with: those set, else those measured fastest for its shape on
    /// this adapter ([`Tiles::from_tuned`]; vec4 products only), else the policy of
    /// [`Tiles::for_problem`].
    pub fn effective_tiles(&self, engine: &Engine) -> Tiles {
        if let Some(tiles) = self.tiles {
            return tiles;
        }
        let shape = self.tune_shape();
        engine
            .autotune()
            .filter(|_| self.vectorised())
            .and_then(|table| table.choice(&TuneShape::Gemm(shape)))
            .and_then(|choice| Tiles::from_tuned(engine, &shape, choice))
            .unwrap_or_else(|| {
                Tiles::for_problem(engine, self.b_layout, self.m * self.batch, self.n)
            })
    }

    /// The product's shape as the tile measurements key it.
    pub fn tune_shape(&self) -> GemmShape {
        GemmShape {
            m: self.m,
            n: self.n,
            k: self.k,
            batch: self.batch,
            row_major_b: self.b_layout == BLayout::RowMajor,
        }
    }

    /// The dispatch writing `io.c`. With row partials, every row of C also gets the dot product
    /// of each tile's finished outputs (bias, ReLU) with the partials' weight, laid out as
    /// [`Matmul::row_partials`] says; a following N -> 1 layer over a group of columns is then
    /// a sum of partials ([`PartialSums`](super::partial_sums::PartialSums)).
    pub fn build(&self, engine: &Engine, io: MatmulIo<'_>) -> Result<Dispatch> {
        let what = "matmul";
        require(self.m > 0 && self.n > 0 && self.k > 0, what, || {
            format!("empty product {}x{}x{}", self.m, self.n, self.k)
        })?;
        let a_k = self.first_part_k();
        require(
            self.a_stride >= a_k && self.c_stride >= self.n,
            what,
            || {
                format!(
                    "row strides a={} c={} are shorter than k={a_k} n={}",
                    self.a_stride, self.c_stride, self.n
                )
            },
        )?;
        let split = self.split_words(&io)?;
        let last = self.batch - 1;
        require_len(
            "matmul A",
            io.a,
            self.a_offset + last * self.a_batch + (self.m - 1) * self.a_stride + a_k,
        )?;
        let b_len = match self.b_layout {
            BLayout::Transposed => self.n * self.k,
            BLayout::RowMajor => {
                require(self.b_stride >= self.n, what, || {
                    format!(
                        "B row stride {} is shorter than n={}",
                        self.b_stride, self.n
                    )
                })?;
                if self.vectorised() {
                    self.k * self.b_stride
                } else {
                    (self.k - 1) * self.b_stride + self.n
                }
            }
        };
        require_len("matmul B", io.b, last * self.b_batch + b_len)?;
        if !io.discard_c {
            require_len(
                "matmul C",
                io.c,
                self.c_offset + last * self.c_batch + (self.m - 1) * self.c_stride + self.n,
            )?;
        }
        if let Some(bias) = io.bias {
            require_len("matmul bias", bias, self.n)?;
        }
        if let Some(r) = io.addend {
            require_len(
                "matmul addend",
                r,
                last * self.addend_batch + (self.m - 1) * self.c_stride + self.n,
            )?;
        }
        let tiles = self.effective_tiles(engine);
        let vec = self.vectorised();
        require(!(self.relu && self.gelu), what, || {
            "ReLU and GELU are exclusive".into()
        })?;
        require(
            !self.gelu || (vec && self.b_layout == BLayout::RowMajor),
            what,
            || "GELU needs the texture kernel (vec4-aligned A and K, row-major B)".into(),
        )?;
        let partial_stride = match (io.row_partials, self.row_partials(engine)) {
            (None, _) => {
                require(!io.discard_c, what, || {
                    "a product that stores no C needs row partials".into()
                })?;
                0
            }
            (Some(rp), Some(layout)) => {
                require(io.addend.is_none(), what, || {
                    "row partials take no addend".into()
                })?;
                require_len("matmul head weight", rp.weight, self.n)?;
                require_len(
                    "matmul row partials",
                    rp.out,
                    self.batch * self.m * layout.stride,
                )?;
                layout.stride
            }
            (Some(_), None) => {
                return Err(crate::error::Error::shape(
                    what,
                    "row partials need the texture kernel (vec4-aligned A and K, row-major B)",
                ))
            }
        };
        let staging = self.effective_staging(engine, &io)?;
        // A C that exists only as its texture mirror is stored as whole texels by the texture
        // kernels.
        let c_texture = io.c.is_texture_only();
        require(
            !c_texture
                || (vec
                    && self.b_layout == BLayout::RowMajor
                    && matches!(staging, Staging::Registers)
                    && io.row_partials.is_none()
                    && self.whole_vec4_rows(io.addend.map(|_| self.addend_batch))),
            what,
            || {
                format!(
                    "C '{}' exists only as a texture: that needs the texture kernel (vec4-aligned A and K, row-major B, no workgroup staging, no row partials) and rows of whole vec4s",
                    io.c.label()
                )
            },
        )?;
        let split_a = io.a_rest.is_some();
        let (kernel, spec, div) = match (vec, self.b_layout, staging) {
            (true, BLayout::RowMajor, Staging::Workgroup { bk4, f16 }) => (
                if io.row_partials.is_some() {
                    &MATMUL_STAGED_PARTIALS
                } else if split_a {
                    &MATMUL_STAGED_SPLIT
                } else {
                    &MATMUL_STAGED
                },
                tiles.tex_spec().with("BK4", bk4).with("STAGE_F16", f16),
                4,
            ),
            (true, BLayout::Transposed, _) => (&LINEAR, tiles.spec(), 4),
            (true, BLayout::RowMajor, _) => {
                let partials = io.row_partials.is_some();
                let lanes = tiles.subgroup_rows(engine);
                let kernel = match (lanes, partials, c_texture) {
                    (Some(_), _, _) if split_a => &MATMUL_TEX_SG_SPLIT,
                    (None, _, _) if split_a => &MATMUL_TEX_SPLIT,
                    (Some(_), true, _) => &MATMUL_TEX_SG_PARTIALS,
                    (Some(_), false, true) => &MATMUL_TEX_SG_TO_TEXTURE,
                    (Some(_), false, false) => &MATMUL_TEX_SG,
                    (None, true, _) => &MATMUL_TEX_PARTIALS,
                    (None, false, true) => &MATMUL_TEX_TO_TEXTURE,
                    (None, false, false) => &MATMUL_TEX,
                };
                (kernel, tiles.register_spec(lanes.unwrap_or(1)), 4)
            }
            (false, layout, _) => (
                &SCALAR,
                tiles
                    .spec()
                    .with("B_TRANSPOSED", layout == BLayout::Transposed),
                1,
            ),
        };
        require(tiles.tn.is_multiple_of(4) || !vec, what, || {
            format!("tile width {} must be a multiple of 4", tiles.tn)
        })?;
        let addend_batch = io.addend.map_or(0, |_| self.addend_batch);
        let vec4_rows = vec && self.whole_vec4_rows(io.addend.map(|_| addend_batch));
        let flags = bit(io.bias.is_some(), flag::BIAS)
            | bit(self.relu, flag::RELU)
            | bit(self.gelu, flag::GELU)
            | bit(io.addend.is_some(), flag::ADDEND)
            | bit(vec4_rows, flag::VEC4_ROWS)
            | bit(io.discard_c, flag::DISCARD);
        let spec = with_flags(engine, kernel, spec, flags);
        let params = Params {
            m: to_u32(what, self.m)?,
            n: to_u32(what, self.n)?,
            k: to_u32(what, self.k)?,
            flags,
            a_stride: to_u32(what, self.a_stride / div)?,
            a_offset: to_u32(what, self.a_offset / div)?,
            c_stride: to_u32(what, self.c_stride)?,
            c_offset: to_u32(what, self.c_offset)?,
            batch: to_u32(what, self.batch)?,
            a_batch: to_u32(what, self.a_batch / div)?,
            b_batch: to_u32(what, self.b_batch / div)?,
            c_batch: to_u32(what, self.c_batch)?,
            r_batch: to_u32(what, addend_batch)?,
            b_stride: to_u32(what, self.b_stride / div)?,
            partial_stride: to_u32(what, partial_stride)?,
            k1_start: split.k1_start,
            k2_start: split.k2_start,
            a1_stride: split.a1_stride,
            a2_stride: split.a2_stride,
            _pad: 0,
        };
        // Bias and addend bindings exist even when the flags leave them unread.
        let unused = engine.unused_storage()?;
        let discarded = engine.discarded_storage()?;
        let gx = groups(what, self.n, (tiles.tn * tiles.wg_x) as usize)?;
        let gy = groups(what, self.m, (tiles.tm * tiles.wg_y) as usize)?;
        let bias = io.bias.unwrap_or(&unused);
        engine.dispatch(DispatchDesc {
            kernel,
            spec,
            params: bytemuck::bytes_of(&params),
            tensors: &match (io.row_partials, io.a_rest) {
                (None, Some([a1, a2])) => {
                    vec![io.a, io.b, bias, io.addend.unwrap_or(&unused), io.c, a1, a2]
                }
                (None, None) => vec![io.a, io.b, bias, io.addend.unwrap_or(&unused), io.c],
                (Some(rp), _) => {
                    let c = if io.discard_c { &discarded } else { io.c };
                    vec![io.a, io.b, bias, &unused, c, rp.weight, rp.out]
                }
            },
            groups: [gx, gy, to_u32(what, self.batch)?],
            flops: self.flops(),
        })
    }

    /// Whether every row of C (and of the addend) starts on a vec4 and holds whole vec4s, so
    /// the texture kernel can store four columns at once.
    fn whole_vec4_rows(&self, r_batch: Option<usize>) -> bool {
        [
            self.n,
            self.c_stride,
            self.c_offset,
            self.c_batch,
            r_batch.unwrap_or(0),
        ]
        .iter()
        .all(|v| v.is_multiple_of(4))
    }
}
