//! The training step's passes over the flat parameter buffers: an Adam step with PyTorch's
//! arithmetic (two learning-rate groups: the backbone's and the rest) and the teacher's EMA.
//! Each runs over one page of the layout ([`crate::train::ParamLayout`]), whose parameters,
//! gradients, moments and teacher copy share their offsets.

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const ADAM: Kernel = Kernel {
    name: "adam",
    source: include_str!("../../shaders/adam.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::ReadWrite,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<AdamParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const EMA: Kernel = Kernel {
    name: "ema",
    source: include_str!("../../shaders/ema.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::ReadWrite, Access::Read],
    params: UniformLayout::of::<EmaParams>(),
    host: &[],
    spec: &[],
};

const WG: usize = 64;

/// Adam's hyper-parameters, as `torch.optim.Adam` takes them (no weight decay, no amsgrad).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct AdamConfig {
    /// The learning rate of every tensor outside the backbone.
    pub lr: f64,
    /// The backbone's learning rate (the official code's `lr * lr_mult_backbone`).
    pub backbone_lr: f64,
    /// The moments' decay rates.
    pub betas: (f64, f64),
    /// Added to the second moment's square root.
    pub eps: f64,
}

impl AdamConfig {
    /// PyTorch's defaults (betas 0.9 and 0.999, eps 1e-8) at one learning rate for all.
    pub fn new(lr: f64) -> Self {
        Self {
            lr,
            backbone_lr: lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
        }
    }
}

/// One Adam step over a page: elements `[0, backbone_end)` are the backbone's, `[backbone_end,
/// trained_end)` the other trained tensors'; the rest of the page (frozen tensors) is left alone.
#[derive(Copy, Clone, Debug)]
pub struct AdamStep {
    /// Where the backbone's tensors end in the page, in floats.
    pub backbone_end: usize,
    /// Where the trained tensors end in the page, in floats.
    pub trained_end: usize,
    /// The hyper-parameters.
    pub config: AdamConfig,
    /// The step's number, from 1 (PyTorch's `state["step"]` after its increment).
    pub step: u64,
}

/// The page's four buffers, all of one length and layout.
#[derive(Copy, Clone)]
pub struct AdamIo<'a> {
    /// The parameters, updated in place.
    pub params: &'a GpuTensor,
    /// Their gradients.
    pub grads: &'a GpuTensor,
    /// The first moments, updated in place.
    pub moment1: &'a GpuTensor,
    /// The second moments, updated in place.
    pub moment2: &'a GpuTensor,
}

impl AdamStep {
    /// The uniform of this step (its bias corrections depend on the step's number): what
    /// [`Engine::update_params`] takes to move a recorded step on.
    pub fn uniform_bytes(&self) -> Result<Vec<u8>> {
        Ok(bytemuck::bytes_of(&self.uniform()?).to_vec())
    }

    fn uniform(&self) -> Result<AdamParams> {
        let what = "adam";
        let (beta1, beta2) = self.config.betas;
        let trained = self.trained_end;
        // As PyTorch computes them: Python floats (f64), used by f32 kernels.
        let t = i32::try_from(self.step).unwrap_or(i32::MAX);
        let bias_correction1 = 1.0 - beta1.powi(t);
        let bias_correction2 = 1.0 - beta2.powi(t);
        Ok(AdamParams {
            trained4: to_u32(what, trained / 4)?,
            backbone4: to_u32(what, self.backbone_end / 4)?,
            _pad: [0; 2],
            one_minus_beta1: (1.0 - beta1) as f32,
            beta2: beta2 as f32,
            one_minus_beta2: (1.0 - beta2) as f32,
            eps: self.config.eps as f32,
            step_size: (self.config.lr / bias_correction1) as f32,
            backbone_step_size: (self.config.backbone_lr / bias_correction1) as f32,
            bias_correction2_sqrt: bias_correction2.sqrt() as f32,
            _pad2: 0.0,
        })
    }

    /// Checks the spans and the buffers and records the step's dispatch.
    pub fn build(&self, engine: &Engine, io: AdamIo<'_>) -> Result<Dispatch> {
        let what = "adam";
        let (backbone, trained) = (self.backbone_end, self.trained_end);
        require(
            backbone.is_multiple_of(4) && trained.is_multiple_of(4) && backbone <= trained,
            what,
            || format!("spans {backbone} and {trained} must be multiples of 4, in order"),
        )?;
        require(self.step >= 1, what, || "steps count from 1".into())?;
        let (beta1, beta2) = self.config.betas;
        require(
            (0.0..1.0).contains(&beta1) && (0.0..1.0).contains(&beta2),
            what,
            || format!("betas ({beta1}, {beta2}) must be in [0, 1)"),
        )?;
        for (name, t) in [
            ("adam params", io.params),
            ("adam grads", io.grads),
            ("adam moment1", io.moment1),
            ("adam moment2", io.moment2),
        ] {
            require_len(name, t, trained)?;
        }
        let params = self.uniform()?;
        engine.dispatch(DispatchDesc {
            kernel: &ADAM,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.params, io.grads, io.moment1, io.moment2],
            groups: grid_2d(groups(what, trained / 4, WG)?),
            flops: (trained * 12) as f64,
        })
    }
}

/// The teacher's EMA over `len` floats of a page from `start` on: `teacher = teacher * m +
/// student * (1 - m)`; with m = 0 a copy (a ResNet teacher's BatchNorm statistics).
#[derive(Copy, Clone, Debug)]
pub struct Ema {
    /// Where the span starts, a multiple of 4.
    pub start: usize,
    /// Floats updated, a multiple of 4.
    pub len: usize,
    /// The momentum m (0 copies the student).
    pub momentum: f64,
}

impl Ema {
    /// The uniform of this update (its momentum), for [`Engine::update_params`].
    pub fn uniform_bytes(&self) -> Result<Vec<u8>> {
        Ok(bytemuck::bytes_of(&self.uniform()?).to_vec())
    }

    fn uniform(&self) -> Result<EmaParams> {
        let what = "ema";
        Ok(EmaParams {
            len4: to_u32(what, self.len / 4)?,
            momentum: self.momentum as f32,
            one_minus_momentum: (1.0 - self.momentum) as f32,
            start4: to_u32(what, self.start / 4)?,
        })
    }

    /// Checks the length and the buffers and records the update's dispatch.
    pub fn build(
        &self,
        engine: &Engine,
        teacher: &GpuTensor,
        student: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "ema";
        require(
            self.len.is_multiple_of(4) && self.start.is_multiple_of(4),
            what,
            || {
                format!(
                    "start {} and length {} must be multiples of 4",
                    self.start, self.len
                )
            },
        )?;
        require((0.0..=1.0).contains(&self.momentum), what, || {
            format!("momentum {} must be in [0, 1]", self.momentum)
        })?;
        require_len("ema teacher", teacher, self.start + self.len)?;
        require_len("ema student", student, self.start + self.len)?;
        let params = self.uniform()?;
        engine.dispatch(DispatchDesc {
            kernel: &EMA,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[teacher, student],
            groups: grid_2d(groups(what, self.len / 4, WG)?),
            flops: (self.len * 3) as f64,
        })
    }
}

/// The official EMA momentum for a 0-based epoch: ResNet's teacher copies the student for
/// three epochs, then follows it ever more slowly; the other backbones start at 0.992.
pub fn ema_momentum(epoch: u64, resnet: bool) -> f64 {
    // The official expressions, in f64 as Python evaluates them.
    if resnet {
        match epoch {
            0..=2 => 0.0,
            3..=5 => 0.992 + (epoch - 3) as f64 * 0.002,
            _ => 0.998,
        }
    } else {
        match epoch {
            0..=2 => 0.992 + epoch as f64 * 0.002,
            _ => 0.998,
        }
    }
}

uniform! {
    struct AdamParams {
        trained4: u32,
        backbone4: u32,
        _pad: [u32; 2],
        one_minus_beta1: f32,
        beta2: f32,
        one_minus_beta2: f32,
        eps: f32,
        step_size: f32,
        backbone_step_size: f32,
        bias_correction2_sqrt: f32,
        _pad2: f32,
    }
}

uniform! {
    struct EmaParams {
        len4: u32,
        momentum: f32,
        one_minus_momentum: f32,
        start4: u32,
    }
}
