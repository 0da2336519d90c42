//! A Linear layer's backward pass beside its forward: the weight gradient dW = dYᵀ·X, the bias
//! gradient (dY's column sums) and ReLU's gradient through its saved output. The input
//! gradient dX = dY·W is a forward product with a row-major B ([`super::Matmul`]). Gradients
//! land at a float offset of their buffer (a parameter's place in a gradient page) and either
//! replace or add to what is there, as autograd sums a weight's gradient over its uses.

use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor, MAX_GROUPS_PER_DIM};
use crate::kernels::matmul::{Matmul, MatmulIo};
use crate::kernels::{bit, groups, require, require_len, row_chunks, to_u32, with_flags};

pub(crate) const WEIGHT_GRAD: Kernel = Kernel {
    name: "matmul_weight_grad",
    source: concat!(
        include_str!("../../../shaders/matmul_weight_grad.wgsl"),
        include_str!("../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<WeightGradParams>(),
    host: &[("FLAG_ACCUMULATE", FLAG_ACCUMULATE)],
    spec: &[],
};

pub(crate) const BIAS_GRAD: Kernel = Kernel {
    name: "bias_grad",
    source: concat!(
        include_str!("../../../shaders/bias_grad.wgsl"),
        include_str!("../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<BiasGradParams>(),
    host: &[("FLAG_ACCUMULATE", FLAG_ACCUMULATE)],
    spec: &[],
};

pub(crate) const BIAS_GRAD_PARTIALS: Kernel = Kernel {
    name: "bias_grad_partials",
    source: include_str!("../../../shaders/bias_grad_partials.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<BiasPartialsParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const RELU_BACKWARD: Kernel = Kernel {
    name: "relu_backward",
    source: include_str!("../../../shaders/relu_backward.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<ReluParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const TRANSPOSE: Kernel = Kernel {
    name: "transpose",
    source: include_str!("../../../shaders/transpose.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<TransposeParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const ADD_INTO: Kernel = Kernel {
    name: "add_into",
    source: include_str!("../../../shaders/add_into.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<AddIntoParams>(),
    host: &[],
    spec: &[],
};

const FLAG_ACCUMULATE: u32 = 1;
const WG: usize = 64;
const WG_2D: u32 = 16;
const ROWS_PER_INVOCATION: usize = 4;

/// `C[n, k] (+)= sum_m A[m, n] B[m, k]`: a Linear layer's weight gradient from its output
/// gradient A = dY `[m, n]` and its input B = X `[m, k]`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct WeightGrad {
    /// Rows of dY and X (every query of the batch).
    pub m: usize,
    /// The layer's outputs (columns of dY, rows of C).
    pub n: usize,
    /// The layer's inputs (columns of X and C), a positive multiple of 4.
    pub k: usize,
    /// Floats between rows of A; `n` when packed.
    pub lda: usize,
    /// Floats between rows of B, a multiple of 4; `k` when packed.
    pub ldb: usize,
    /// Where C starts in its buffer, a multiple of 4 floats.
    pub c_offset: usize,
    /// Add the product to C instead of replacing it.
    pub accumulate: bool,
}

impl WeightGrad {
    /// Packed operands, C at the start of its buffer, replaced.
    pub fn new(m: usize, n: usize, k: usize) -> Self {
        Self {
            m,
            n,
            k,
            lda: n,
            ldb: k,
            c_offset: 0,
            accumulate: false,
        }
    }

    /// Checks the shapes and tensors and records the dispatches (one per
    /// [`ROWS_PER_DISPATCH`](crate::kernels::ROWS_PER_DISPATCH) rows of dY and X).
    pub fn build(
        &self,
        engine: &Engine,
        dy: &GpuTensor,
        x: &GpuTensor,
        c: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let what = "weight gradient";
        let (m, n, k) = (self.m, self.n, self.k);
        require(m > 0 && n > 0 && k > 0, what, || {
            format!("empty product {m}x{n}x{k}")
        })?;
        require(
            k.is_multiple_of(4) && self.ldb.is_multiple_of(4) && self.c_offset.is_multiple_of(4),
            what,
            || {
                format!(
                    "k {k}, ldb {} and offset {} must be multiples of 4",
                    self.ldb, self.c_offset
                )
            },
        )?;
        require(self.lda >= n && self.ldb >= k, what, || {
            format!(
                "row strides {} and {} below {n} and {k}",
                self.lda, self.ldb
            )
        })?;
        require_len("weight gradient dY", dy, (m - 1) * self.lda + n)?;
        require_len("weight gradient X", x, (m - 1) * self.ldb + k)?;
        require_len("weight gradient C", c, self.c_offset + n * k)?;
        let row_blocks = n.div_ceil(ROWS_PER_INVOCATION);
        let grid = [
            groups(what, k / 4, WG_2D as usize)?,
            groups(what, row_blocks, WG_2D as usize)?,
            1,
        ];
        row_chunks(m, self.accumulate)
            .map(|(start, rows, accumulate)| {
                let flags = bit(accumulate, FLAG_ACCUMULATE);
                let params = WeightGradParams {
                    m: to_u32(what, rows)?,
                    n: to_u32(what, n)?,
                    k4: to_u32(what, k / 4)?,
                    lda: to_u32(what, self.lda)?,
                    ldb4: to_u32(what, self.ldb / 4)?,
                    c_offset4: to_u32(what, self.c_offset / 4)?,
                    flags,
                    m_start: to_u32(what, start)?,
                };
                engine.dispatch(DispatchDesc {
                    kernel: &WEIGHT_GRAD,
                    spec: with_flags(engine, &WEIGHT_GRAD, Spec::new(), flags),
                    params: bytemuck::bytes_of(&params),
                    tensors: &[dy, x, c],
                    groups: grid,
                    flops: (2 * rows * n * k) as f64,
                })
            })
            .collect()
    }
}

/// Scratch of [`WeightGrad::build_as_gemm`]: `transposed` holds `n * m` floats (dY turned into
/// columns), `product` `n * k`.
#[derive(Copy, Clone)]
pub struct WeightGradScratch<'a> {
    /// dYᵀ of one chunk of rows.
    pub transposed: &'a GpuTensor,
    /// The chunk's product, added into C.
    pub product: &'a GpuTensor,
}

/// Most rows of dY and X [`WeightGrad::build_as_gemm`] reduces over: the GEMM's inner
/// dimension, whose vec4 loop llvmpipe ends after 65535 iterations.
pub const GEMM_ROWS: usize = 131072;

impl WeightGrad {
    /// Whether [`WeightGrad::build_as_gemm`] takes this product: rows a multiple of 4 (the
    /// GEMM's inner dimension in vec4s), packed operands, enough work to pay for the transpose.
    pub fn gemm_suits(&self) -> bool {
        self.m.is_multiple_of(4)
            && self.m <= GEMM_ROWS
            && self.lda == self.n
            && self.ldb == self.k
            && self.m * self.n * self.k >= 1 << 20
    }

    /// The same product through the forward's GEMM: dY's rows turned into columns
    /// (`transpose`), `dYᵀ · X` on the forward tiles, then added into C at `c_offset` (or
    /// written there when not accumulating). Needs [`WeightGrad::gemm_suits`].
    pub fn build_as_gemm(
        &self,
        engine: &Engine,
        scratch: WeightGradScratch<'_>,
        dy: &GpuTensor,
        x: &GpuTensor,
        c: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let what = "weight gradient";
        require(self.gemm_suits(), what, || {
            format!("{self:?} does not suit the GEMM path")
        })?;
        let (m, n, k) = (self.m, self.n, self.k);
        require(
            k.is_multiple_of(4) && self.c_offset.is_multiple_of(4),
            what,
            || format!("k {k} and offset {} must be multiples of 4", self.c_offset),
        )?;
        require_len("weight gradient dY", dy, m * n)?;
        require_len("weight gradient X", x, m * k)?;
        require_len("weight gradient C", c, self.c_offset + n * k)?;
        require_len("weight gradient product", scratch.product, n * k)?;
        require(m <= GEMM_ROWS, what, || {
            format!("{m} rows: the GEMM path reduces over at most {GEMM_ROWS}")
        })?;
        require_len("weight gradient transposed dY", scratch.transposed, n * m)?;
        let transpose = transpose(engine, (dy, scratch.transposed), (m, n, n), 0, m)?;
        let gemm = Matmul::new(n, k, m)
            .b_layout(super::BLayout::RowMajor)
            .b_stride(k)
            .build(
                engine,
                MatmulIo::new(scratch.transposed, x, scratch.product),
            )?;
        let add = AddIntoParams {
            len4: to_u32(what, n * k / 4)?,
            offset4: to_u32(what, self.c_offset / 4)?,
            replace: u32::from(!self.accumulate),
            _pad: 0,
        };
        let add = engine.dispatch(DispatchDesc {
            kernel: &ADD_INTO,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&add),
            tensors: &[scratch.product, c],
            groups: grid_2d(groups(what, n * k / 4, WG)?),
            flops: (n * k) as f64,
        })?;
        let work = vec![transpose, gemm, add];
        Ok(work)
    }
}

/// `out[c * out_rows + r] = src[offset + r * stride + c]` for the `rows` x `cols` block (zero
/// for `rows <= r < out_rows`): the transpose of a gradient before a weight-gradient GEMM.
pub(crate) fn transpose(
    engine: &Engine,
    (src, out): (&GpuTensor, &GpuTensor),
    (rows, cols, stride): (usize, usize, usize),
    offset: usize,
    out_rows: usize,
) -> Result<Dispatch> {
    let what = "transpose";
    require(rows <= out_rows && cols <= stride, what, || {
        format!("{rows} rows into {out_rows}, {cols} columns of a {stride}-float row")
    })?;
    if rows > 0 {
        require_len("transpose source", src, offset + (rows - 1) * stride + cols)?;
    }
    require_len("transpose output", out, cols * out_rows)?;
    let params = TransposeParams {
        rows: to_u32(what, rows)?,
        cols: to_u32(what, cols)?,
        stride: to_u32(what, stride)?,
        offset: to_u32(what, offset)?,
        out_rows: to_u32(what, out_rows)?,
        _pad: [0; 3],
    };
    engine.dispatch(DispatchDesc {
        kernel: &TRANSPOSE,
        spec: Spec::new(),
        params: bytemuck::bytes_of(&params),
        tensors: &[src, out],
        groups: [groups(what, out_rows, 16)?, groups(what, cols, 16)?, 1],
        flops: 0.0,
    })
}

/// `c[n] (+)= sum_m a[m, n]`: a Linear layer's bias gradient from its output gradient.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct BiasGrad {
    /// Rows of dY.
    pub m: usize,
    /// Columns of dY: the layer's outputs.
    pub n: usize,
    /// Floats between rows of dY; `n` when packed.
    pub lda: usize,
    /// Where the gradient starts in its buffer.
    pub c_offset: usize,
    /// Add to the buffer instead of replacing.
    pub accumulate: bool,
}

impl BiasGrad {
    /// A packed dY, the gradient at the start of its buffer, replaced.
    pub fn new(m: usize, n: usize) -> Self {
        Self {
            m,
            n,
            lda: n,
            c_offset: 0,
            accumulate: false,
        }
    }

    /// Checks the shapes and tensors and records the dispatches (one per
    /// [`ROWS_PER_DISPATCH`](crate::kernels::ROWS_PER_DISPATCH) rows of dY).
    pub fn build(&self, engine: &Engine, dy: &GpuTensor, c: &GpuTensor) -> Result<Vec<Dispatch>> {
        let what = "bias gradient";
        let (m, n) = (self.m, self.n);
        require(m > 0 && n > 0 && self.lda >= n, what, || {
            format!("{m} rows of {n} at stride {}", self.lda)
        })?;
        require_len("bias gradient dY", dy, (m - 1) * self.lda + n)?;
        require_len("bias gradient", c, self.c_offset + n)?;
        let blocks = m.div_ceil(BIAS_BLOCK_ROWS);
        if n.is_multiple_of(4) && self.lda.is_multiple_of(4) && m >= 4 * BIAS_BLOCK_ROWS {
            if let Ok(y) = u32::try_from(blocks) {
                if y <= MAX_GROUPS_PER_DIM {
                    return self.build_in_blocks(engine, dy, c, blocks);
                }
            }
        }
        row_chunks(m, self.accumulate)
            .map(|(start, rows, accumulate)| {
                let flags = bit(accumulate, FLAG_ACCUMULATE);
                let params = BiasGradParams {
                    m: to_u32(what, rows)?,
                    n: to_u32(what, n)?,
                    lda: to_u32(what, self.lda)?,
                    c_offset: to_u32(what, self.c_offset)?,
                    flags,
                    m_start: to_u32(what, start)?,
                    _pad: [0; 2],
                };
                engine.dispatch(DispatchDesc {
                    kernel: &BIAS_GRAD,
                    spec: with_flags(engine, &BIAS_GRAD, Spec::new(), flags),
                    params: bytemuck::bytes_of(&params),
                    tensors: &[dy, c],
                    groups: [groups(what, n, WG)?, 1, 1],
                    flops: (rows * n) as f64,
                })
            })
            .collect()
    }
}

/// Rows of dY each partial sum of a wide bias gradient covers.
const BIAS_BLOCK_ROWS: usize = 64;

impl BiasGrad {
    /// Whole vec4 columns and many rows: the sums of blocks of rows first (each invocation
    /// walking a short block for four columns, so every core and lane has work), then those
    /// partials added up by the column kernel, into a scratch tensor of its own.
    fn build_in_blocks(
        &self,
        engine: &Engine,
        dy: &GpuTensor,
        c: &GpuTensor,
        blocks: usize,
    ) -> Result<Vec<Dispatch>> {
        let what = "bias gradient";
        let n = self.n;
        let partials = engine.tensor("bias gradient partial sums", &[blocks * n])?;
        let params = BiasPartialsParams {
            m: to_u32(what, self.m)?,
            n4: to_u32(what, n / 4)?,
            lda4: to_u32(what, self.lda / 4)?,
            blocks: to_u32(what, blocks)?,
        };
        let first = engine.dispatch(DispatchDesc {
            kernel: &BIAS_GRAD_PARTIALS,
            spec: Spec::new()
                .with("WG", WG as u32)
                .with("BLOCK_ROWS", BIAS_BLOCK_ROWS as u32),
            params: bytemuck::bytes_of(&params),
            tensors: &[dy, &partials],
            groups: [groups(what, n / 4, WG)?, to_u32(what, blocks)?, 1],
            flops: (self.m * n) as f64,
        })?;
        let mut work = vec![first];
        work.extend(
            BiasGrad {
                m: blocks,
                n,
                lda: n,
                ..*self
            }
            .build(engine, &partials, c)?,
        );
        Ok(work)
    }
}

/// ReLU's backward in place: `grad = grad * (y > 0)` over `len` floats (a multiple of 4), `y`
/// the ReLU's saved output.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ReluBackward {
    /// Floats of y and grad.
    pub len: usize,
}

impl ReluBackward {
    /// Checks the tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, y: &GpuTensor, grad: &GpuTensor) -> Result<Dispatch> {
        let what = "relu backward";
        require(self.len.is_multiple_of(4), what, || {
            format!("length {} must be a multiple of 4", self.len)
        })?;
        require_len("relu backward output", y, self.len)?;
        require_len("relu backward gradient", grad, self.len)?;
        let params = ReluParams {
            len4: to_u32(what, self.len / 4)?,
            _pad: [0; 3],
        };
        engine.dispatch(DispatchDesc {
            kernel: &RELU_BACKWARD,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[y, grad],
            groups: grid_2d(groups(what, self.len / 4, WG)?),
            flops: 0.0,
        })
    }
}

uniform! {
    struct WeightGradParams {
        m: u32,
        n: u32,
        k4: u32,
        lda: u32,
        ldb4: u32,
        c_offset4: u32,
        flags: u32,
        m_start: u32,
    }
}

uniform! {
    struct BiasGradParams {
        m: u32,
        n: u32,
        lda: u32,
        c_offset: u32,
        flags: u32,
        m_start: u32,
        _pad: [u32; 2],
    }
}

uniform! {
    struct BiasPartialsParams {
        m: u32,
        n4: u32,
        lda4: u32,
        blocks: u32,
    }
}

uniform! {
    struct TransposeParams {
        rows: u32,
        cols: u32,
        stride: u32,
        offset: u32,
        out_rows: u32,
        _pad: [u32; 3],
    }
}

uniform! {
    struct AddIntoParams {
        len4: u32,
        offset4: u32,
        replace: u32,
        _pad: u32,
    }
}

uniform! {
    struct ReluParams {
        len4: u32,
        _pad: [u32; 3],
    }
}
