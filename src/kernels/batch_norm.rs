//! BatchNorm in training mode: the batch statistics of one view (mean and biased variance per
//! channel over every pixel of the batch), the running statistics PyTorch keeps (momentum,
//! unbiased variance), the normalisation with ResNet's residual and ReLU fused after it, and
//! its backward through the statistics. Inference folds BatchNorm into the convolution
//! ([`super::conv2d::fold_batch_norm`]) instead.

use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::kernels::{bit, groups, require, require_len, to_u32, with_flags};

pub(crate) const PARTIALS: Kernel = Kernel {
    name: "batch_norm_partials",
    source: include_str!("../../shaders/batch_norm_partials.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<PartialsParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const FINALIZE: Kernel = Kernel {
    name: "batch_norm_finalize",
    source: concat!(
        include_str!("../../shaders/batch_norm_finalize.wgsl"),
        include_str!("../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<FinalizeParams>(),
    host: &[
        ("FLAG_RUNNING", FLAG_RUNNING),
        ("FLAG_ACCUMULATE", FLAG_ACCUMULATE),
    ],
    spec: &[],
};

pub(crate) const APPLY: Kernel = Kernel {
    name: "batch_norm_apply",
    source: concat!(
        include_str!("../../shaders/batch_norm_apply.wgsl"),
        include_str!("../../shaders/flags.wgsl")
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
    params: UniformLayout::of::<ApplyParams>(),
    host: &[("FLAG_RESIDUAL", FLAG_RESIDUAL), ("FLAG_RELU", FLAG_RELU)],
    spec: &[],
};

const FLAG_RUNNING: u32 = 1 << 0;
const FLAG_ACCUMULATE: u32 = 1 << 1;
const FLAG_RESIDUAL: u32 = 1 << 0;
const FLAG_RELU: u32 = 1 << 1;
const WG: usize = 64;
const WG_X: usize = 16;
const WG_Y: usize = 4;
/// At most this many row blocks, so the finishing pass walks few partials.
const MAX_BLOCKS: usize = 1024;
/// At least this many rows per block, so small views are not all partials.
const MIN_BLOCK_ROWS: usize = 64;
/// llvmpipe ends a loop statement after 65535 iterations.
const MAX_BLOCK_ROWS: usize = 65535;

const MODE_SUM: u32 = 0;
const MODE_VARIANCE: u32 = 1;
const MODE_BACKWARD: u32 = 2;
const MODE_EVALUATION: u32 = 3;

/// One training-mode BatchNorm over a channels-last view of `rows` pixels (batch · height ·
/// width) by `channels`, a multiple of 4. Its parameters and running statistics sit at float
/// offsets of the run's buffers (see `train::layout`).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct BatchNormTrain {
    /// Pixels of the view, over which each channel is normalised.
    pub rows: usize,
    /// Channels, a positive multiple of 4.
    pub channels: usize,
    /// Added to the variance (PyTorch's default 1e-5).
    pub eps: f32,
    /// Moves the running statistics by this much (PyTorch's 0.1); `None` leaves them (a
    /// forward whose statistics are not kept).
    pub momentum: Option<f32>,
    /// Where gamma (`weight`) is in the parameter buffer.
    pub gamma_offset: usize,
    /// Where beta (`bias`) is in the parameter buffer.
    pub beta_offset: usize,
    /// Where `running_mean` is in the running statistics' buffer.
    pub mean_offset: usize,
    /// Where `running_var` is in the running statistics' buffer.
    pub var_offset: usize,
}

/// The tensors of a training-mode BatchNorm forward.
#[derive(Copy, Clone)]
pub struct BatchNormForwardIo<'a> {
    /// `[rows, channels]` input (the convolution's output).
    pub x: &'a GpuTensor,
    /// Added after the normalisation when given (a residual block's shortcut).
    pub residual: Option<&'a GpuTensor>,
    /// The parameter buffer holding gamma and beta.
    pub params: &'a GpuTensor,
    /// The buffer holding the running statistics (read and moved only with a momentum; always
    /// bound).
    pub running: &'a GpuTensor,
    /// [`BatchNormTrain::stats_len`] floats the backward reads again: keep them with the view.
    pub stats: &'a GpuTensor,
    /// [`BatchNormTrain::partials_len`] floats of scratch.
    pub partials: &'a GpuTensor,
    /// `[rows, channels]` output.
    pub y: &'a GpuTensor,
}

/// The tensors of a training-mode BatchNorm backward.
#[derive(Copy, Clone)]
pub struct BatchNormBackwardIo<'a> {
    /// The forward's input.
    pub x: &'a GpuTensor,
    /// The gradient of the forward's output (before any residual: the same tensor).
    pub dy: &'a GpuTensor,
    /// The parameter buffer holding gamma.
    pub params: &'a GpuTensor,
    /// The statistics the forward wrote; the backward adds its sums after them.
    pub stats: &'a GpuTensor,
    /// [`BatchNormTrain::partials_len`] floats of scratch.
    pub partials: &'a GpuTensor,
    /// The gradient buffer receiving dgamma and dbeta at `grad_gamma` and `grad_beta`.
    pub grads: &'a GpuTensor,
    /// `[rows, channels]` input gradient, replaced.
    pub dx: &'a GpuTensor,
}

/// Where the backward puts the parameters' gradients.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct BatchNormGrads {
    /// dgamma's offset in the gradient buffer.
    pub gamma_offset: usize,
    /// dbeta's offset in the gradient buffer.
    pub beta_offset: usize,
    /// Add to the gradient buffer instead of replacing.
    pub accumulate: bool,
}

impl BatchNormTrain {
    /// PyTorch's defaults (eps 1e-5, momentum 0.1) for a view, every offset 0.
    pub fn new(rows: usize, channels: usize) -> Self {
        Self {
            rows,
            channels,
            eps: 1e-5,
            momentum: Some(0.1),
            gamma_offset: 0,
            beta_offset: 0,
            mean_offset: 0,
            var_offset: 0,
        }
    }

    /// Floats of the statistics tensor: mean, invstd, and the backward's two sums.
    pub fn stats_len(&self) -> usize {
        4 * self.channels
    }

    /// Floats of the partial-sums scratch.
    pub fn partials_len(&self) -> usize {
        2 * self.blocks().0 * self.channels
    }

    /// (blocks, rows per block) of the reductions.
    fn blocks(&self) -> (usize, usize) {
        let block_rows = self.rows.div_ceil(MAX_BLOCKS).max(MIN_BLOCK_ROWS);
        (self.rows.div_ceil(block_rows).max(1), block_rows)
    }

    fn check(&self) -> Result<()> {
        let what = "batch norm";
        require(
            self.rows > 1 && self.channels > 0 && self.channels.is_multiple_of(4),
            what,
            || {
                // PyTorch refuses one value per channel in training too: its variance is 0/0.
                format!(
                    "{} rows of {} channels (at least 2 rows; channels a positive multiple of 4)",
                    self.rows, self.channels
                )
            },
        )?;
        require(self.blocks().1 <= MAX_BLOCK_ROWS, what, || {
            format!("{} rows is more than one view can hold", self.rows)
        })?;
        require(self.eps.is_finite() && self.eps >= 0.0, what, || {
            format!("eps {}", self.eps)
        })
    }

    /// Checks the tensors and records the forward: the mean, the variance (and the running
    /// statistics' move), then the normalisation.
    pub fn build_forward(
        &self,
        engine: &Engine,
        io: BatchNormForwardIo<'_>,
    ) -> Result<Vec<Dispatch>> {
        self.training_forward(engine, io, false)
    }

    /// [`Self::build_forward`] with a ReLU after the normalisation (and the residual).
    pub fn build_forward_relu(
        &self,
        engine: &Engine,
        io: BatchNormForwardIo<'_>,
    ) -> Result<Vec<Dispatch>> {
        self.training_forward(engine, io, true)
    }

    /// The forward in evaluation mode, as the EMA teacher runs it: normalised by the running
    /// statistics at `mean_offset` and `var_offset` of `io.running` (left as they are), then
    /// the residual and the ReLU when `relu`. `io.partials` is not read.
    pub fn build_evaluation(
        &self,
        engine: &Engine,
        io: BatchNormForwardIo<'_>,
        relu: bool,
    ) -> Result<Vec<Dispatch>> {
        self.check_forward(&io, true)?;
        Ok(vec![
            self.finalize(
                engine,
                MODE_EVALUATION,
                0,
                (self.mean_offset, self.var_offset),
                io.partials,
                io.stats,
                io.running,
            )?,
            self.normalise(engine, &io, relu)?,
        ])
    }

    fn training_forward(
        &self,
        engine: &Engine,
        io: BatchNormForwardIo<'_>,
        relu: bool,
    ) -> Result<Vec<Dispatch>> {
        self.check_forward(&io, self.momentum.is_some())?;
        require_len("batch norm partials", io.partials, self.partials_len())?;
        let mut passes = Vec::with_capacity(5);
        for mode in [MODE_SUM, MODE_VARIANCE] {
            passes.push(self.partials(engine, mode, io.x, io.x, io.stats, io.partials)?);
            let flags = bit(
                mode == MODE_VARIANCE && self.momentum.is_some(),
                FLAG_RUNNING,
            );
            passes.push(self.finalize(
                engine,
                mode,
                flags,
                (self.mean_offset, self.var_offset),
                io.partials,
                io.stats,
                io.running,
            )?);
        }
        passes.push(self.normalise(engine, &io, relu)?);
        Ok(passes)
    }

    /// The forward's checks; the running statistics' buffer only when `running` is read.
    fn check_forward(&self, io: &BatchNormForwardIo<'_>, running: bool) -> Result<()> {
        self.check()?;
        let len = self.rows * self.channels;
        require_len("batch norm input", io.x, len)?;
        require_len("batch norm output", io.y, len)?;
        if let Some(r) = io.residual {
            require_len("batch norm residual", r, len)?;
        }
        self.check_params("batch norm parameters", io.params)?;
        if running {
            require_len(
                "batch norm running statistics",
                io.running,
                self.mean_offset.max(self.var_offset) + self.channels,
            )?;
        }
        require_len("batch norm statistics", io.stats, self.stats_len())
    }

    /// `y = (x - mean) * invstd * gamma + beta (+ residual) (ReLU)` from the statistics.
    fn normalise(
        &self,
        engine: &Engine,
        io: &BatchNormForwardIo<'_>,
        relu: bool,
    ) -> Result<Dispatch> {
        let flags = bit(io.residual.is_some(), FLAG_RESIDUAL) | bit(relu, FLAG_RELU);
        self.apply(
            engine,
            0,
            flags,
            io.x,
            io.residual.unwrap_or(io.x),
            io.stats,
            io.params,
            io.y,
        )
    }

    /// Checks the tensors and records the backward: the two sums, dgamma and dbeta, then the
    /// input gradient. A ReLU after the forward is undone first ([`super::matmul::ReluBackward`]);
    /// a residual's gradient is dy itself.
    pub fn build_backward(
        &self,
        engine: &Engine,
        grads: BatchNormGrads,
        io: BatchNormBackwardIo<'_>,
    ) -> Result<Vec<Dispatch>> {
        self.check()?;
        let len = self.rows * self.channels;
        require_len("batch norm input", io.x, len)?;
        require_len("batch norm output gradient", io.dy, len)?;
        require_len("batch norm input gradient", io.dx, len)?;
        self.check_params("batch norm parameters", io.params)?;
        require_len(
            "batch norm parameter gradients",
            io.grads,
            grads.gamma_offset.max(grads.beta_offset) + self.channels,
        )?;
        require_len("batch norm statistics", io.stats, self.stats_len())?;
        require_len("batch norm partials", io.partials, self.partials_len())?;
        Ok(vec![
            self.partials(engine, MODE_BACKWARD, io.x, io.dy, io.stats, io.partials)?,
            self.finalize(
                engine,
                MODE_BACKWARD,
                bit(grads.accumulate, FLAG_ACCUMULATE),
                (grads.gamma_offset, grads.beta_offset),
                io.partials,
                io.stats,
                io.grads,
            )?,
            self.apply(engine, 1, 0, io.x, io.dy, io.stats, io.params, io.dx)?,
        ])
    }

    fn check_params(&self, what: &str, params: &GpuTensor) -> Result<()> {
        require_len(
            what,
            params,
            self.gamma_offset.max(self.beta_offset) + self.channels,
        )
    }

    fn partials(
        &self,
        engine: &Engine,
        mode: u32,
        x: &GpuTensor,
        dy: &GpuTensor,
        stats: &GpuTensor,
        partials: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "batch norm sums";
        let (blocks, block_rows) = self.blocks();
        let c4 = self.channels / 4;
        let params = PartialsParams {
            rows: to_u32(what, self.rows)?,
            c4: to_u32(what, c4)?,
            block_rows: to_u32(what, block_rows)?,
            mode,
        };
        engine.dispatch(DispatchDesc {
            kernel: &PARTIALS,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[x, dy, stats, partials],
            groups: [groups(what, c4, WG_X)?, groups(what, blocks, WG_Y)?, 1],
            flops: (self.rows * self.channels * 2) as f64,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn finalize(
        &self,
        engine: &Engine,
        mode: u32,
        flags: u32,
        (offset_a, offset_b): (usize, usize),
        partials: &GpuTensor,
        stats: &GpuTensor,
        out: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "batch norm statistics";
        let params = FinalizeParams {
            channels: to_u32(what, self.channels)?,
            blocks: to_u32(what, self.blocks().0)?,
            rows: to_u32(what, self.rows)?,
            mode,
            eps: self.eps,
            momentum: self.momentum.unwrap_or(0.0),
            offset_a: to_u32(what, offset_a)?,
            offset_b: to_u32(what, offset_b)?,
            flags,
            _pad: [0; 3],
        };
        engine.dispatch(DispatchDesc {
            kernel: &FINALIZE,
            spec: with_flags(engine, &FINALIZE, Spec::new(), flags),
            params: bytemuck::bytes_of(&params),
            tensors: &[partials, stats, out],
            groups: [groups(what, self.channels, WG)?, 1, 1],
            flops: 0.0,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn apply(
        &self,
        engine: &Engine,
        mode: u32,
        flags: u32,
        x: &GpuTensor,
        other: &GpuTensor,
        stats: &GpuTensor,
        params: &GpuTensor,
        out: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "batch norm";
        let len4 = self.rows * self.channels / 4;
        let uniform = ApplyParams {
            len4: to_u32(what, len4)?,
            c4: to_u32(what, self.channels / 4)?,
            rows: to_u32(what, self.rows)?,
            mode,
            gamma_offset: to_u32(what, self.gamma_offset)?,
            beta_offset: to_u32(what, self.beta_offset)?,
            flags,
            _pad: 0,
        };
        engine.dispatch(DispatchDesc {
            kernel: &APPLY,
            spec: with_flags(engine, &APPLY, Spec::new(), flags),
            params: bytemuck::bytes_of(&uniform),
            tensors: &[x, other, stats, params, out],
            groups: grid_2d(groups(what, len4, WG)?),
            flops: (self.rows * self.channels * 4) as f64,
        })
    }
}

uniform! {
    struct PartialsParams {
        rows: u32,
        c4: u32,
        block_rows: u32,
        mode: u32,
    }
}

uniform! {
    struct FinalizeParams {
        channels: u32,
        blocks: u32,
        rows: u32,
        mode: u32,
        eps: f32,
        momentum: f32,
        offset_a: u32,
        offset_b: u32,
        flags: u32,
        _pad: [u32; 3],
    }
}

uniform! {
    struct ApplyParams {
        len4: u32,
        c4: u32,
        rows: u32,
        mode: u32,
        gamma_offset: u32,
        beta_offset: u32,
        flags: u32,
        _pad: u32,
    }
}
