//! Attention backward's rows per invocation ([`AttentionBackward::candidates`]) timed on the
//! adapter: the three passes together, on scratch operands of the shape (packed rows).

use crate::error::Result;
use crate::gpu::{AttentionShape, Engine, TileChoice};
use crate::kernels::attention::{AttentionBackward, AttentionBackwardIo};

fn choice(rows: usize) -> TileChoice {
    [rows as u32, 0, 0, 0]
}

/// The candidates and each one's time: the sum of its three passes' best of three.
pub(super) fn measure(engine: &Engine, shape: &AttentionShape) -> Result<super::Timed> {
    let list = AttentionBackward::candidates(engine, shape);
    let choices: Vec<TileChoice> = list.iter().copied().map(choice).collect();
    if list.len() < 2 {
        return Ok((choices, Vec::new()));
    }
    let width = shape.heads * shape.head_dim;
    let queries = shape.batch * shape.nq * width;
    let keys = shape.batch * shape.nk * width;
    let tensor = |what: &str, len: usize| engine.tensor(&format!("autotune {what}"), &[len]);
    let (q, o, d_o, d_q) = (
        tensor("Q", queries)?,
        tensor("O", queries)?,
        tensor("dO", queries)?,
        tensor("dQ", queries)?,
    );
    let (kv, d_k, d_v) = (
        tensor("K, V", keys)?,
        tensor("dK", keys)?,
        tensor("dV", keys)?,
    );
    let stats = tensor("stats", 2 * shape.batch * shape.heads * shape.nq)?;
    let problem =
        AttentionBackward::packed(shape.nq, shape.nk, shape.heads, shape.head_dim, shape.batch);
    let io = AttentionBackwardIo {
        q: &q,
        k: &kv,
        v: &kv,
        o: &o,
        d_o: &d_o,
        stats: &stats,
        d_q: &d_q,
        d_k: &d_k,
        d_v: &d_v,
    };
    let mut times = Vec::with_capacity(list.len());
    for rows in list {
        let mut total = 0.0;
        for pass in problem.build_owning(engine, io, rows)? {
            total += super::best_of_three(engine, &pass)?;
        }
        times.push((choice(rows), total));
    }
    Ok((choices, times))
}
