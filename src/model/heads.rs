//! The nine scoring heads, with their first Linear layers fused into one GEMM.

use crate::error::Result;
use crate::gpu::{Dispatch, Engine, GpuTensor, TensorAllocator};
use crate::kernels::scoring::Head;
use crate::model::layers::{part, Linear};
use crate::model::weights::WeightFile;

pub struct Heads {
    /// `[9 * ffn, d]`: every head's first layer, in [`Head::ALL`] order.
    first: Linear,
    /// The imitation head's middle layer `[ffn, ffn]`.
    imi_mid: Linear,
    /// Each head's last layer `[1, ffn]`.
    last: Vec<Linear>,
    pub ffn: usize,
}

pub struct HeadScratch {
    hidden: GpuTensor,
    imi_hidden: GpuTensor,
}

impl Heads {
    pub fn load(engine: &Engine, wf: &WeightFile, prefix: &str, d: usize) -> Result<Self> {
        let ffn = wf
            .shape(&format!("{prefix}.imi.0.weight"))?
            .first()
            .copied()
            .unwrap_or(0);
        let mut w = Vec::with_capacity(9 * ffn * d);
        let mut b = Vec::with_capacity(9 * ffn);
        let mut last = Vec::with_capacity(9);
        for head in Head::ALL {
            let p = format!("{prefix}.{}", head.key());
            w.extend(wf.take(&format!("{p}.0.weight"), &[ffn, d])?);
            b.extend(wf.take(&format!("{p}.0.bias"), &[ffn])?);
            let out = if head == Head::Imitation { "4" } else { "2" };
            last.push(Linear::load(
                engine,
                wf,
                &format!("{p}.{out}"),
                1,
                ffn,
                true,
            )?);
        }
        Ok(Self {
            first: Linear::from_data(engine, prefix, &w, Some(&b), 9 * ffn, d)?,
            imi_mid: Linear::load(engine, wf, &format!("{prefix}.imi.2"), ffn, ffn, true)?,
            last,
            ffn,
        })
    }

    /// Rows per chunk: the fused hidden layer (`rows x 9 * ffn`) must fit one storage binding.
    /// The rows are spread evenly over the fewest chunks (8192 rows in 96 MiB: four chunks of
    /// 2048, not three of 2730 and one of 2).
    pub fn chunk_rows(&self, engine: &Engine, n: usize) -> usize {
        let limit = engine
            .limits()
            .max_storage_buffer_binding_size
            .min(96 << 20) as usize;
        let most = (limit / (9 * self.ffn * 4)).clamp(1, n.max(1));
        let chunks = n.max(1).div_ceil(most);
        n.max(1).div_ceil(chunks)
    }

    pub fn scratch(&self, alloc: &mut TensorAllocator, chunk: usize) -> Result<HeadScratch> {
        Ok(HeadScratch {
            hidden: alloc.tensor("head hidden", &[chunk, 9 * self.ffn])?,
            imi_hidden: alloc.tensor("imitation hidden", &[chunk, self.ffn])?,
        })
    }

    /// Logits `[batch, 9, n]` (head-major, as the scoring kernel reads them) from `x`
    /// (`[batch * n, d]`), `chunk` rows at a time.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        &self,
        engine: &Engine,
        s: &HeadScratch,
        batch: usize,
        n: usize,
        chunk: usize,
        x: &GpuTensor,
        logits: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let f = self.ffn;
        let d = self.first.in_features;
        let wide = 9 * f;
        let imi = Head::ALL.len() - 1;
        let mut work = Vec::new();
        for b in 0..batch {
            for c0 in (0..n).step_by(chunk) {
                let rows = chunk.min(n - c0);
                let hidden = vec![self
                    .first
                    .product(rows)
                    .relu(true)
                    .a_view(d, (b * n + c0) * d)
                    .build(
                        engine,
                        x,
                        &self.first.weight,
                        self.first.bias.as_ref(),
                        &s.hidden,
                    )?];
                let imitation = vec![self
                    .imi_mid
                    .product(rows)
                    .relu(true)
                    .a_view(wide, imi * f)
                    .build(
                        engine,
                        &s.hidden,
                        &self.imi_mid.weight,
                        self.imi_mid.bias.as_ref(),
                        &s.imi_hidden,
                    )?];
                let mut gemvs = Vec::with_capacity(self.last.len());
                for (h, last) in self.last.iter().enumerate() {
                    let (a, stride, offset) = if h == imi {
                        (&s.imi_hidden, f, 0)
                    } else {
                        (&s.hidden, wide, h * f)
                    };
                    gemvs.push(
                        last.product(rows)
                            .a_view(stride, offset)
                            .c_view(1, (b * 9 + h) * n + c0)
                            .build(engine, a, &last.weight, last.bias.as_ref(), logits)?,
                    );
                }
                work.extend(part("hidden", hidden));
                work.extend(part("imitation", imitation));
                work.extend(part("logits", gemvs));
            }
        }
        Ok(work)
    }
}
