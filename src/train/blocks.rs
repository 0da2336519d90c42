//! The head's building blocks in training mode: a Linear layer and a LayerNorm whose parameters
//! live in the run's pages, and `nn.TransformerDecoderLayer` (post-norm, ReLU, no dropout) with
//! its whole backward. Each block copies its parameters out of the pages once per step
//! ([`TrainLinear::repack`]) into the layouts the forward and backward kernels read, and writes
//! its gradients back at the parameters' offsets, adding to what is there (autograd sums a
//! parameter's gradient over its uses: the student's four views, the batch).

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::attention::{
    Attention, AttentionBackward, AttentionBackwardIo, AttentionIo, View,
};
use crate::kernels::conv2d::ConvRepack;
use crate::kernels::layernorm::{LayerNorm, LayerNormBackward, LayerNormBackwardIo, LayerNormIo};
use crate::kernels::matmul::{
    BLayout, BiasGrad, Matmul, MatmulIo, ReluBackward, WeightGrad, WeightGradScratch,
};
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

/// Copies `len` floats at `at` of a page into `out` (a 1x1 "weight" with one input channel
/// is the floats themselves, then three zero rows).
fn copy_floats(
    engine: &Engine,
    pages: &[GpuTensor],
    at: Place,
    len: usize,
    out: &GpuTensor,
) -> Result<Dispatch> {
    ConvRepack {
        out_c: len,
        in_c: 1,
        kernel: 1,
        offset: at.offset,
        flip: false,
    }
    .build(engine, page(pages, at.page)?, out)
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
                        &[4 * out_features.next_multiple_of(4)],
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
        let copy = |what: &str| {
            engine.tensor(
                &format!("{prefix} {what}"),
                &[4 * width.next_multiple_of(4)],
            )
        };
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

/// `nn.TransformerDecoderLayer(d, heads, ffn, dropout=0, batch_first=True)`: self-attention,
/// cross-attention to the memory, feed-forward, each followed by its residual LayerNorm.
pub struct TrainDecoderLayer {
    d: usize,
    heads: usize,
    ffn: usize,
    self_qkv: TrainLinear,
    self_out: TrainLinear,
    cross_q: TrainLinear,
    cross_kv: TrainLinear,
    cross_out: TrainLinear,
    linear1: TrainLinear,
    linear2: TrainLinear,
    norm1: TrainNorm,
    norm2: TrainNorm,
    norm3: TrainNorm,
}

/// The shape of one decoder layer's run: `batch` items of `queries` query rows and `tokens`
/// memory rows.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct DecoderRows {
    /// Batch items.
    pub batch: usize,
    /// Query rows per item.
    pub queries: usize,
    /// Memory rows per item.
    pub tokens: usize,
}

/// One layer's forward, recorded, with what its backward reads.
pub struct DecoderTape {
    /// The forward.
    pub forward: Vec<Dispatch>,
    /// `[batch * queries, d]`.
    pub output: GpuTensor,
    rows: DecoderRows,
    input: GpuTensor,
    memory: GpuTensor,
    saved: Saved,
}

/// A decoder layer's activations, kept from its forward to its backward.
struct Saved {
    qkv: GpuTensor,
    attn: GpuTensor,
    proj: GpuTensor,
    x1: GpuTensor,
    q2: GpuTensor,
    kv: GpuTensor,
    cross: GpuTensor,
    proj2: GpuTensor,
    x2: GpuTensor,
    hidden: GpuTensor,
    ff: GpuTensor,
}

/// One layer's backward, recorded.
pub struct DecoderBackward {
    /// The dispatches.
    pub backward: Vec<Dispatch>,
    /// The gradient of the layer's input queries.
    pub d_input: GpuTensor,
    /// The gradient of the memory: this layer's, plus the one given to
    /// [`TrainDecoderLayer::backward`].
    pub d_memory: GpuTensor,
}

impl TrainDecoderLayer {
    /// The layer at `prefix` (`...layers.{i}`) of `layout`.
    pub fn load(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        (d, heads, ffn): (usize, usize, usize),
    ) -> Result<Self> {
        let lin = |name: &str, shape| {
            TrainLinear::load(engine, layout, &format!("{prefix}.{name}"), shape, true)
        };
        let norm =
            |name: &str| TrainNorm::load(engine, layout, &format!("{prefix}.{name}"), d, 1e-5);
        let in_proj = |attn: &str| -> Result<(Place, Place)> {
            Ok((
                Place::of(
                    layout,
                    &format!("{prefix}.{attn}.in_proj_weight"),
                    &[3 * d, d],
                )?,
                Place::of(layout, &format!("{prefix}.{attn}.in_proj_bias"), &[3 * d])?,
            ))
        };
        let (sw, sb) = in_proj("self_attn")?;
        let (cw, cb) = in_proj("multihead_attn")?;
        let label = |what: &str| format!("{prefix} {what}");
        Ok(Self {
            d,
            heads,
            ffn,
            self_qkv: TrainLinear::new(engine, &label("self qkv"), (3 * d, d), sw, Some(sb))?,
            self_out: lin("self_attn.out_proj", (d, d))?,
            cross_q: TrainLinear::new(engine, &label("cross q"), (d, d), cw, Some(cb))?,
            cross_kv: TrainLinear::new(
                engine,
                &label("cross kv"),
                (2 * d, d),
                cw.skip(d * d),
                Some(cb.skip(d)),
            )?,
            cross_out: lin("multihead_attn.out_proj", (d, d))?,
            linear1: lin("linear1", (ffn, d))?,
            linear2: lin("linear2", (d, ffn))?,
            norm1: norm("norm1")?,
            norm2: norm("norm2")?,
            norm3: norm("norm3")?,
        })
    }

    fn linears(&self) -> [&TrainLinear; 7] {
        [
            &self.self_qkv,
            &self.self_out,
            &self.cross_q,
            &self.cross_kv,
            &self.cross_out,
            &self.linear1,
            &self.linear2,
        ]
    }

    /// The copies out of the parameter pages.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let mut work = Vec::new();
        for l in self.linears() {
            work.extend(l.repack(engine, params)?);
        }
        for n in [&self.norm1, &self.norm2, &self.norm3] {
            work.extend(n.repack(engine, params)?);
        }
        Ok(work)
    }

    /// Records the layer's forward over `input` (`[batch * queries, d]`) and `memory`
    /// (`[batch * tokens, d]`).
    pub fn forward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        rows: DecoderRows,
        (input, memory): (&GpuTensor, &GpuTensor),
    ) -> Result<DecoderTape> {
        let (d, ffn, heads) = (self.d, self.ffn, self.heads);
        let (b, n, t) = (rows.batch, rows.queries, rows.tokens);
        let (m, mt) = (b * n, b * t);
        let hd = d / heads;
        let mut take = |label: &str, r: usize, w: usize| arena.tensor(label, &[r, w]);
        let qkv = take("decoder qkv", m, 3 * d);
        let attn = take("decoder self attention", m, d);
        let proj = take("decoder self projection", m, d);
        let x1 = take("decoder x1", m, d);
        let q2 = take("decoder cross q", m, d);
        let kv = take("decoder memory kv", mt, 2 * d);
        let cross = take("decoder cross attention", m, d);
        let proj2 = take("decoder cross projection", m, d);
        let x2 = take("decoder x2", m, d);
        let hidden = take("decoder hidden", m, ffn);
        let ff = take("decoder ffn out", m, d);
        let output = take("decoder output", m, d);

        let qkv_view = View::rows(3 * d).batched(n * 3 * d);
        let packed = |r: usize| View::rows(d).batched(r * d);
        let kv_view = View::rows(2 * d).batched(t * 2 * d);
        let self_attention = Attention::new(n, n, heads, hd).batched(b).views(
            qkv_view,
            qkv_view.at(d),
            qkv_view.at(2 * d),
            packed(n),
        );
        let cross_attention = Attention::new(n, t, heads, hd).batched(b).views(
            packed(n),
            kv_view,
            kv_view.at(d),
            packed(n),
        );
        let forward = vec![
            self.self_qkv.forward(engine, m, (input, &qkv), false)?,
            self_attention.build(
                engine,
                AttentionIo {
                    q: &qkv,
                    k: &qkv,
                    v: &qkv,
                    o: &attn,
                },
            )?,
            self.self_out.forward(engine, m, (&attn, &proj), false)?,
            self.norm1.forward(engine, m, (input, &proj, &x1))?,
            self.cross_q.forward(engine, m, (&x1, &q2), false)?,
            self.cross_kv.forward(engine, mt, (memory, &kv), false)?,
            cross_attention.build(
                engine,
                AttentionIo {
                    q: &q2,
                    k: &kv,
                    v: &kv,
                    o: &cross,
                },
            )?,
            self.cross_out.forward(engine, m, (&cross, &proj2), false)?,
            self.norm2.forward(engine, m, (&x1, &proj2, &x2))?,
            self.linear1.forward(engine, m, (&x2, &hidden), true)?,
            self.linear2.forward(engine, m, (&hidden, &ff), false)?,
            self.norm3.forward(engine, m, (&x2, &ff, &output))?,
        ];

        Ok(DecoderTape {
            forward,
            output,
            rows,
            input: input.clone(),
            memory: memory.clone(),
            saved: Saved {
                qkv,
                attn,
                proj,
                x1,
                q2,
                kv,
                cross,
                proj2,
                x2,
                hidden,
                ff,
            },
        })
    }

    /// Records the backward of `tape` from `d_output`, the gradient of its output: adds every
    /// parameter's gradient to `grads`, writes the input's gradient, and the memory's plus
    /// `d_memory_so_far` (the layers after this one, which share the memory) when given.
    pub fn backward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        grads: &[GpuTensor],
        tape: &DecoderTape,
        d_output: &GpuTensor,
        d_memory_so_far: Option<&GpuTensor>,
    ) -> Result<DecoderBackward> {
        let (d, ffn, heads) = (self.d, self.ffn, self.heads);
        let rows = tape.rows;
        let (b, n, t) = (rows.batch, rows.queries, rows.tokens);
        let (m, mt) = (b * n, b * t);
        let hd = d / heads;
        let (input, memory) = (&tape.input, &tape.memory);
        let Saved {
            qkv,
            attn,
            proj,
            x1,
            q2,
            kv,
            cross,
            proj2,
            x2,
            hidden,
            ff,
        } = &tape.saved;
        let qkv_view = View::rows(3 * d).batched(n * 3 * d);
        let packed = |r: usize| View::rows(d).batched(r * d);
        let kv_view = View::rows(2 * d).batched(t * 2 * d);

        let g = |arena: &mut Arena, label: &str, w: usize, r: usize| arena.tensor(label, &[r, w]);
        let mut backward = Vec::new();
        // Feed-forward block.
        let d_s3 = g(arena, "decoder d ffn sum", d, m);
        backward.extend(
            self.norm3
                .backward(engine, arena, grads, m, (x2, ff, d_output, &d_s3))?,
        );
        let d_hidden = g(arena, "decoder d hidden", ffn, m);
        backward.extend(self.linear2.backward(
            engine,
            arena,
            grads,
            m,
            (hidden, &d_s3),
            Some((&d_hidden, None)),
        )?);
        backward.push(ReluBackward { len: m * ffn }.build(engine, hidden, &d_hidden)?);
        let d_x2 = g(arena, "decoder d x2", d, m);
        backward.extend(self.linear1.backward(
            engine,
            arena,
            grads,
            m,
            (x2, &d_hidden),
            Some((&d_x2, Some(&d_s3))),
        )?);
        // Cross-attention block.
        let d_s2 = g(arena, "decoder d cross sum", d, m);
        backward.extend(
            self.norm2
                .backward(engine, arena, grads, m, (x1, proj2, &d_x2, &d_s2))?,
        );
        let d_cross = g(arena, "decoder d cross attention", d, m);
        backward.extend(self.cross_out.backward(
            engine,
            arena,
            grads,
            m,
            (cross, &d_s2),
            Some((&d_cross, None)),
        )?);
        let d_q2 = g(arena, "decoder d cross q", d, m);
        let d_kv = g(arena, "decoder d memory kv", 2 * d, mt);
        let cross_stats = arena.tensor("decoder cross attention stats", &[b * heads * n * 2]);
        let cross_back = AttentionBackward {
            q: packed(n),
            k: kv_view,
            v: kv_view.at(d),
            o: packed(n),
            d_o: packed(n),
            d_q: packed(n),
            d_k: kv_view,
            d_v: kv_view.at(d),
            ..AttentionBackward::packed(n, t, heads, hd, b)
        };
        backward.extend(cross_back.build(
            engine,
            AttentionBackwardIo {
                q: q2,
                k: kv,
                v: kv,
                o: cross,
                d_o: &d_cross,
                stats: &cross_stats,
                d_q: &d_q2,
                d_k: &d_kv,
                d_v: &d_kv,
            },
        )?);
        // The memory feeds every layer of the decoder: its gradient is this layer's plus what
        // the layers after it gave.
        let d_memory = g(arena, "decoder d memory", d, mt);
        backward.extend(self.cross_kv.backward(
            engine,
            arena,
            grads,
            mt,
            (memory, &d_kv),
            Some((&d_memory, d_memory_so_far)),
        )?);
        let d_x1 = g(arena, "decoder d x1", d, m);
        backward.extend(self.cross_q.backward(
            engine,
            arena,
            grads,
            m,
            (x1, &d_q2),
            Some((&d_x1, Some(&d_s2))),
        )?);
        // Self-attention block.
        let d_s1 = g(arena, "decoder d self sum", d, m);
        backward.extend(self.norm1.backward(
            engine,
            arena,
            grads,
            m,
            (input, proj, &d_x1, &d_s1),
        )?);
        let d_attn = g(arena, "decoder d self attention", d, m);
        backward.extend(self.self_out.backward(
            engine,
            arena,
            grads,
            m,
            (attn, &d_s1),
            Some((&d_attn, None)),
        )?);
        let d_qkv = g(arena, "decoder d qkv", 3 * d, m);
        let self_stats = arena.tensor("decoder self attention stats", &[b * heads * n * 2]);
        let self_back = AttentionBackward {
            q: qkv_view,
            k: qkv_view.at(d),
            v: qkv_view.at(2 * d),
            d_q: qkv_view,
            d_k: qkv_view.at(d),
            d_v: qkv_view.at(2 * d),
            ..AttentionBackward::packed(n, n, heads, hd, b)
        };
        backward.extend(self_back.build(
            engine,
            AttentionBackwardIo {
                q: qkv,
                k: qkv,
                v: qkv,
                o: attn,
                d_o: &d_attn,
                stats: &self_stats,
                d_q: &d_qkv,
                d_k: &d_qkv,
                d_v: &d_qkv,
            },
        )?);
        let d_input = g(arena, "decoder d input", d, m);
        backward.extend(self.self_qkv.backward(
            engine,
            arena,
            grads,
            m,
            (input, &d_qkv),
            Some((&d_input, Some(&d_s1))),
        )?);
        Ok(DecoderBackward {
            backward,
            d_input,
            d_memory,
        })
    }
}
