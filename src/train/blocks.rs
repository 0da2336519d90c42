//! The head's building blocks in training mode: a Linear layer and a LayerNorm whose parameters
//! live in the run's pages (the decoder layer built from them is in `train::decoder`). Each block copies its parameters out of the pages once per step
//! ([`TrainLinear::repack`]) into the layouts the forward and backward kernels read, and writes
//! its gradients back at the parameters' offsets, adding to what is there (autograd sums a
//! parameter's gradient over its uses: the student's four views, the batch).

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::broadcast::Broadcast;
use crate::kernels::conv2d::ConvRepack;
use crate::kernels::layernorm::{LayerNorm, LayerNormBackward, LayerNormBackwardIo, LayerNormIo};
use crate::kernels::matmul::{BLayout, BiasGrad, Matmul, MatmulIo, WeightGrad, WeightGradScratch};
use crate::train::layout::ParamLayout;

/// Where one tensor (or a run of rows of it) sits: its page and first float.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Place {
    /// The page holding it.
    pub page: usize,
    /// Its first float in the page.
    pub offset: usize,
}

impl Place {
    /// The tensor `name` of `layout`, which must have `shape`.
    pub fn of(layout: &ParamLayout, name: &str, shape: &[usize]) -> Result<Self> {
        let e = layout.get(name).ok_or_else(|| {
            Error::shape("training graph", format!("the layout has no tensor {name}"))
        })?;
        if e.shape != shape {
            return Err(Error::shape(
                name,
                format!(
                    "shape {:?} in the layout, the model needs {shape:?}",
                    e.shape
                ),
            ));
        }
        Ok(Self {
            page: e.page,
            offset: e.offset,
        })
    }

    /// `floats` further into the same tensor.
    pub fn skip(self, floats: usize) -> Self {
        Self {
            offset: self.offset + floats,
            ..self
        }
    }
}

/// The page `i` of `pages`.
pub fn page(pages: &[GpuTensor], i: usize) -> Result<&GpuTensor> {
    pages.get(i).ok_or_else(|| {
        Error::shape(
            "training graph",
            format!("no page {i} among {}", pages.len()),
        )
    })
}

/// The run's buffers, one tensor per page of the layout.
#[derive(Copy, Clone)]
pub struct Pages<'a> {
    /// The student's parameters (and running statistics).
    pub params: &'a [GpuTensor],
    /// Their gradients, which backward passes add to.
    pub grads: &'a [GpuTensor],
}

/// Copies `len` floats at `at` of a page into `out`, rounded up to whole vec4s (a tensor's slot
/// in a page is padded to 64 floats, so the rounding reads its own padding).
fn copy_floats(
    engine: &Engine,
    pages: &[GpuTensor],
    at: Place,
    len: usize,
    out: &GpuTensor,
) -> Result<Dispatch> {
    Broadcast::copy(len.next_multiple_of(4), at.offset).build(engine, page(pages, at.page)?, out)
}

/// A Linear layer `y = x Wᵀ (+ b)` whose `[out, in]` weight (`in` a multiple of 4) and bias sit
/// in the pages.
pub struct TrainLinear {
    /// Output features.
    pub out_features: usize,
    /// Input features, a multiple of 4.
    pub in_features: usize,
    weight: Place,
    bias: Option<Place>,
    /// `Wᵀ`, `[in, out]` with rows padded to 4: the forward's B.
    forward_weight: GpuTensor,
    /// `W`, `[out (padded to 4), in]`: the input gradient's B.
    backward_weight: GpuTensor,
    bias_copy: Option<GpuTensor>,
}

impl TrainLinear {
    /// The layer whose weight is `rows` rows of `[*, in]` starting at `weight` and whose bias,
    /// if any, the matching `rows` floats at `bias` (a slice of `in_proj` for cross-attention's
    /// queries or keys and values).
    pub fn new(
        engine: &Engine,
        label: &str,
        (out_features, in_features): (usize, usize),
        weight: Place,
        bias: Option<Place>,
    ) -> Result<Self> {
        if !in_features.is_multiple_of(4) || in_features == 0 || out_features == 0 {
            return Err(Error::shape(
                label,
                format!(
                    "{out_features}x{in_features} Linear: inputs must be a positive multiple of 4"
                ),
            ));
        }
        let packed = |flip| ConvRepack {
            out_c: out_features,
            in_c: in_features,
            kernel: 1,
            offset: 0,
            flip,
        };
        Ok(Self {
            out_features,
            in_features,
            weight,
            bias,
            forward_weight: engine.tensor(&format!("{label} weight"), &[packed(false).len()])?,
            backward_weight: engine
                .tensor(&format!("{label} weight (backward)"), &[packed(true).len()])?,
            bias_copy: bias
                .map(|_| {
                    engine.tensor(
                        &format!("{label} bias"),
                        &[out_features.next_multiple_of(4)],
                    )
                })
                .transpose()?,
        })
    }

    /// `{prefix}.weight` `[out, in]` and, with `bias`, `{prefix}.bias` of `layout`.
    pub fn load(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        (out_features, in_features): (usize, usize),
        bias: bool,
    ) -> Result<Self> {
        let weight = Place::of(
            layout,
            &format!("{prefix}.weight"),
            &[out_features, in_features],
        )?;
        let bias = bias
            .then(|| Place::of(layout, &format!("{prefix}.bias"), &[out_features]))
            .transpose()?;
        Self::new(engine, prefix, (out_features, in_features), weight, bias)
    }

    /// A 1x1 convolution `{prefix}` (`[out, in, 1, 1]` weight and a bias) as the Linear
    /// layer it is over channels-last pixels.
    pub fn conv1x1(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        (out_features, in_features): (usize, usize),
    ) -> Result<Self> {
        let weight = Place::of(
            layout,
            &format!("{prefix}.weight"),
            &[out_features, in_features, 1, 1],
        )?;
        let bias = Place::of(layout, &format!("{prefix}.bias"), &[out_features])?;
        Self::new(
            engine,
            prefix,
            (out_features, in_features),
            weight,
            Some(bias),
        )
    }

    /// The forward's product over `rows` rows, for callers to batch or view before building
    /// it with [`TrainLinear::io`].
    pub fn matmul(&self, rows: usize) -> Matmul {
        Matmul::new(rows, self.out_features, self.in_features)
            .b_layout(BLayout::RowMajor)
            .b_stride(self.out_features.next_multiple_of(4))
    }

    /// The forward's tensors: `y = x Wᵀ + b`.
    pub fn io<'a>(&'a self, x: &'a GpuTensor, y: &'a GpuTensor) -> MatmulIo<'a> {
        MatmulIo::new(x, &self.forward_weight, y).bias(self.bias_copy.as_ref())
    }

    /// The copies out of the parameter pages; run once per step, after the optimiser.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let packed = |flip| ConvRepack {
            out_c: self.out_features,
            in_c: self.in_features,
            kernel: 1,
            offset: self.weight.offset,
            flip,
        };
        let weights = page(params, self.weight.page)?;
        let mut work = vec![
            packed(false).build(engine, weights, &self.forward_weight)?,
            packed(true).build(engine, weights, &self.backward_weight)?,
        ];
        if let (Some(at), Some(copy)) = (self.bias, &self.bias_copy) {
            work.push(copy_floats(engine, params, at, self.out_features, copy)?);
        }
        Ok(work)
    }

    /// `y = x Wᵀ + b` (+ `addend`) (ReLU) over `rows` packed rows.
    pub fn forward(
        &self,
        engine: &Engine,
        rows: usize,
        (x, y): (&GpuTensor, &GpuTensor),
        relu: bool,
    ) -> Result<Dispatch> {
        self.matmul(rows).relu(relu).build(engine, self.io(x, y))
    }

    /// The backward over `rows` rows: adds dW = dyᵀ x and db = sum(dy) to the gradient pages,
    /// and when `dx` is given writes `dx = dy W (+ addend)` there.
    pub fn backward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        grads: &[GpuTensor],
        rows: usize,
        (x, dy): (&GpuTensor, &GpuTensor),
        dx: Option<(&GpuTensor, Option<&GpuTensor>)>,
    ) -> Result<Vec<Dispatch>> {
        let (n, k) = (self.out_features, self.in_features);
        let grad = WeightGrad {
            c_offset: self.weight.offset,
            accumulate: true,
            ..WeightGrad::new(rows, n, k)
        };
        let weights = page(grads, self.weight.page)?;
        // Large products run on the forward's GEMM tiles, through dY turned into columns.
        let mut work = if grad.gemm_suits() {
            let transposed = arena.tensor("weight gradient dY columns", &[n, rows]);
            let product = arena.tensor("weight gradient product", &[n, k]);
            let scratch = WeightGradScratch {
                transposed: &transposed,
                product: &product,
            };
            grad.build_as_gemm(engine, scratch, dy, x, weights)?
        } else {
            grad.build(engine, dy, x, weights)?
        };
        if let Some(at) = self.bias {
            work.extend(
                BiasGrad {
                    c_offset: at.offset,
                    accumulate: true,
                    ..BiasGrad::new(rows, n)
                }
                .build(engine, dy, page(grads, at.page)?)?,
            );
        }
        if let Some((dx, addend)) = dx {
            let mut io = MatmulIo::new(dy, &self.backward_weight, dx);
            if let Some(a) = addend {
                io = io.addend(a);
            }
            work.push(
                Matmul::new(rows, k, n)
                    .b_layout(BLayout::RowMajor)
                    .b_stride(k)
                    .build(engine, io)?,
            );
        }
        Ok(work)
    }
}

/// A LayerNorm whose `[width]` weight and bias sit in the pages.
pub struct TrainNorm {
    width: usize,
    eps: f32,
    gamma: Place,
    beta: Place,
    gamma_copy: GpuTensor,
    beta_copy: GpuTensor,
}

impl TrainNorm {
    /// `{prefix}.weight` and `{prefix}.bias` of `layout`.
    pub fn load(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        width: usize,
        eps: f32,
    ) -> Result<Self> {
        let copy =
            |what: &str| engine.tensor(&format!("{prefix} {what}"), &[width.next_multiple_of(4)]);
        Ok(Self {
            width,
            eps,
            gamma: Place::of(layout, &format!("{prefix}.weight"), &[width])?,
            beta: Place::of(layout, &format!("{prefix}.bias"), &[width])?,
            gamma_copy: copy("weight")?,
            beta_copy: copy("bias")?,
        })
    }

    /// The copies out of the parameter pages.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        Ok(vec![
            copy_floats(engine, params, self.gamma, self.width, &self.gamma_copy)?,
            copy_floats(engine, params, self.beta, self.width, &self.beta_copy)?,
        ])
    }

    /// `out = LN(x + y)`.
    pub fn forward(
        &self,
        engine: &Engine,
        rows: usize,
        (x, y, out): (&GpuTensor, &GpuTensor, &GpuTensor),
    ) -> Result<Dispatch> {
        LayerNorm::new(rows, self.width, self.eps).build(
            engine,
            LayerNormIo {
                x,
                y: Some(y),
                gamma: &self.gamma_copy,
                beta: &self.beta_copy,
                out,
            },
        )
    }

    /// The gradient of `x + y` into `d_in`, and the parameters' gradients added to the pages.
    pub fn backward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        grads: &[GpuTensor],
        rows: usize,
        (x, y, d_out, d_in): (&GpuTensor, &GpuTensor, &GpuTensor, &GpuTensor),
    ) -> Result<Vec<Dispatch>> {
        if self.gamma.page != self.beta.page {
            return Err(Error::shape(
                "training graph",
                "a LayerNorm's weight and bias sit on different pages",
            ));
        }
        let stats = arena.tensor("layernorm backward stats", &[rows * 2]);
        LayerNormBackward {
            rows,
            width: self.width,
            eps: self.eps,
            gamma_offset: self.gamma.offset,
            beta_offset: self.beta.offset,
            accumulate: true,
        }
        .build(
            engine,
            LayerNormBackwardIo {
                x,
                y: Some(y),
                gamma: &self.gamma_copy,
                d_out,
                stats: &stats,
                d_in,
                grads: page(grads, self.gamma.page)?,
            },
        )
    }
}
