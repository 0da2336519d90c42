//! One thin wrapper per shader: its uniform layout, its checks and its grid.
//!
//! Every wrapper has the same shape: a plain struct of the problem's geometry (sizes, strides,
//! flags; tile sizes as `tiles: Option<..>`, set with `with_tiles`), a `..Io` struct naming the
//! tensors it reads and writes, and `build(&self, engine, io)`, which checks both and records a
//! [`Dispatch`](crate::gpu::Dispatch) (Winograd, three steps, records a `Vec`). Running it is
//! the caller's business.

pub mod attention;
pub mod batch_norm;
pub mod broadcast;
pub mod conv2d;
pub mod gather;
pub mod layernorm;
pub mod loss;
pub mod matmul;
pub mod optim;
pub mod partial_sums;
pub mod photometric;
pub(crate) mod plan_output;
pub mod pool;
pub mod preprocess;
pub mod scoring;
pub mod space_to_depth;
pub mod squeeze_excite;
pub mod tokens;
pub mod topk;
pub mod tune;
pub mod winograd;

use crate::error::{Error, Result};
use crate::gpu::shader::{Kernel, Spec};
use crate::gpu::{Engine, GpuTensor};

/// Every kernel, for validation without a GPU (each shader file at least once).
pub const ALL: &[&Kernel] = &[
    &attention::KERNEL,
    &attention::STAGED,
    &attention::BACKWARD_STATS,
    &attention::BACKWARD_DQ,
    &attention::BACKWARD_DKDV,
    &batch_norm::PARTIALS,
    &batch_norm::FINALIZE,
    &batch_norm::APPLY,
    &broadcast::KERNEL,
    &conv2d::KERNEL,
    &conv2d::STAGED,
    &conv2d::SUBGROUP,
    &conv2d::REPACK,
    &conv2d::DATA_GRAD,
    &conv2d::COL2IM,
    &conv2d::WEIGHT_GRAD,
    &conv2d::IM2COL,
    &conv2d::WEIGHT_SCATTER,
    &gather::KERNEL,
    &gather::BACKWARD,
    &gather::TAKE,
    &layernorm::KERNEL,
    &layernorm::WIDE,
    &layernorm::WIDE_STORAGE,
    &layernorm::BACKWARD_ROWS,
    &layernorm::BACKWARD_PARAMS,
    &photometric::MEAN,
    &photometric::COLOUR,
    &photometric::BLUR,
    &loss::BCE,
    &loss::SOFT_CE,
    &loss::REDUCE_SUM,
    &loss::IMITATION_TARGETS,
    &matmul::LINEAR,
    &matmul::MATMUL_TEX,
    &matmul::MATMUL_TEX_PARTIALS,
    &matmul::MATMUL_TEX_SG,
    &matmul::MATMUL_TEX_SG_PARTIALS,
    &matmul::MATMUL_TEX_TO_TEXTURE,
    &matmul::MATMUL_TEX_SG_TO_TEXTURE,
    &matmul::MATMUL_STAGED,
    &matmul::MATMUL_STAGED_PARTIALS,
    &matmul::MATMUL_TEX_SPLIT,
    &matmul::MATMUL_TEX_SG_SPLIT,
    &matmul::MATMUL_STAGED_SPLIT,
    &matmul::SCALAR,
    &matmul::WEIGHT_GRAD,
    &matmul::BIAS_GRAD,
    &matmul::BIAS_GRAD_PARTIALS,
    &matmul::RELU_BACKWARD,
    &matmul::TRANSPOSE,
    &matmul::ADD_INTO,
    &optim::ADAM,
    &optim::EMA,
    &partial_sums::KERNEL,
    &plan_output::KERNEL,
    &pool::MAX,
    &pool::ADAPTIVE,
    &pool::MAX_STORAGE,
    &pool::ADAPTIVE_STORAGE,
    &pool::MAX_BACKWARD,
    &preprocess::KERNEL,
    &preprocess::TEXTURES,
    &scoring::KERNEL,
    &space_to_depth::KERNEL,
    &space_to_depth::STORAGE,
    &squeeze_excite::MEAN,
    &squeeze_excite::EXCITE,
    &squeeze_excite::MEAN_STORAGE,
    &squeeze_excite::EXCITE_STORAGE,
    &tokens::KERNEL,
    &topk::KERNEL,
    &winograd::INPUT,
    &winograd::OUTPUT,
    &winograd::INPUT_STORAGE,
    &winograd::OUTPUT_STORAGE,
    &winograd::INPUT_F2,
    &winograd::OUTPUT_F2,
    &winograd::INPUT_STORAGE_F2,
    &winograd::OUTPUT_STORAGE_F2,
];

/// Whether every one of `tensors` can be bound as a storage buffer: it has one (weights may
/// exist only as textures) and it is within the binding limit.
pub(crate) fn storage_bindable(engine: &Engine, tensors: &[&GpuTensor]) -> bool {
    let limit = engine.limits().max_storage_buffer_binding_size;
    tensors
        .iter()
        .all(|t| !t.is_texture_only() && t.size_bytes() <= limit)
}

/// Whether a kernel with a storage-buffer variant reads `tensors` from their buffers rather than
/// texture mirrors: the tuning's choice (GPUs), when they can be bound so.
pub(crate) fn reads_storage(engine: &Engine, tensors: &[&GpuTensor]) -> bool {
    engine.tuning().storage_activations && storage_bindable(engine, tensors)
}

/// `spec` with `kernel`'s epilogue `flags` compiled in where the tuning asks for it
/// (`Tuning::compiled_flags`, llvmpipe: its masked `if`s pay for branches a flag switches
/// off); the uniform carries them too, which is where the kernel reads them otherwise. Only
/// the flags the kernel declares (its `FLAG_*` host constants) are compiled in, so flags it
/// ignores do not make identical pipelines.
pub(crate) fn with_flags(engine: &Engine, kernel: &Kernel, spec: Spec, flags: u32) -> Spec {
    if !engine.tuning().compiled_flags {
        return spec;
    }
    let declared = kernel
        .host
        .iter()
        .filter(|(name, _)| name.starts_with("FLAG_"))
        .fold(0, |mask, (_, bit)| mask | bit);
    spec.with("FLAGS_COMPILED", 1u32)
        .with("FLAGS", flags & declared)
}

/// `flag` when `on`: one bit of a uniform's `flags`.
pub(crate) fn bit(on: bool, flag: u32) -> u32 {
    if on {
        flag
    } else {
        0
    }
}

/// Fails unless `t` holds at least `needed` 32-bit elements.
pub(crate) fn require_len(what: &str, t: &GpuTensor, needed: usize) -> Result<()> {
    if t.len() < needed {
        return Err(Error::shape(
            what,
            format!(
                "needs {needed} elements, tensor {:?} has {}",
                t.shape(),
                t.len()
            ),
        ));
    }
    Ok(())
}

pub(crate) fn require(cond: bool, what: &str, detail: impl FnOnce() -> String) -> Result<()> {
    if cond {
        Ok(())
    } else {
        Err(Error::shape(what, detail()))
    }
}

pub(crate) fn to_u32(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(what, format!("{v} does not fit in 32 bits")))
}

/// Rows one dispatch of a training kernel's walk down a column takes: llvmpipe ends a loop
/// statement after 65535 iterations in all, so longer walks are several dispatches, each
/// adding to the last.
pub(crate) const ROWS_PER_DISPATCH: usize = 32768;

/// `(first row, rows, accumulate)` of each dispatch of a walk over `m` rows: the first adds to
/// the gradient only when asked, the others add to what the first wrote.
pub(crate) fn row_chunks(m: usize, accumulate: bool) -> impl Iterator<Item = (usize, usize, bool)> {
    (0..m).step_by(ROWS_PER_DISPATCH).map(move |start| {
        let rows = ROWS_PER_DISPATCH.min(m - start);
        (start, rows, accumulate || start > 0)
    })
}

pub(crate) fn groups(what: &str, n: usize, per_group: usize) -> Result<u32> {
    to_u32(what, n.div_ceil(per_group))
}
