//! Attention's candidate tiles per adapter class, and their measurement.

use crate::error::Result;
use crate::gpu::{AdapterClass, AttentionShape, Engine, TileChoice};
use crate::kernels::attention::{Attention, AttentionIo, AttentionTiles};

/// The candidates for `shape` on `engine`: the built-in rules' choice first, then the other
/// tiles its class runs well (on llvmpipe with shared fetches one key per lane, as the kernel
/// that shares them needs).
pub fn candidates(engine: &Engine, shape: &AttentionShape) -> Vec<AttentionTiles> {
    let rules = AttentionTiles::for_engine(engine, shape.nq, shape.head_dim);
    let tuning = engine.tuning();
    let lanes = tuning.subgroup_operands;
    let tiles = |tq, tk, wg| AttentionTiles { tq, tk, wg };
    let others = if lanes > 0 {
        vec![
            tiles(2, lanes, 64),
            tiles(4, lanes, 64),
            tiles(8, lanes, 64),
            tiles(4, lanes, 16),
        ]
    } else if tuning.class == AdapterClass::Gpu {
        vec![
            tiles(1, 2, 64),
            tiles(1, 4, 64),
            tiles(2, 4, 64),
            tiles(2, 8, 64),
            tiles(1, 4, 128),
        ]
    } else {
        vec![tiles(8, 4, 64), tiles(8, 8, 16)]
    };
    let mut list = vec![rules];
    for t in others {
        if !list.contains(&t) {
            list.push(t);
        }
    }
    list
}

/// A choice from a table, if it is one of today's candidates for `shape`.
pub fn checked(
    engine: &Engine,
    shape: &AttentionShape,
    choice: TileChoice,
) -> Option<AttentionTiles> {
    let [tq, tk, wg, _] = choice;
    let tiles = AttentionTiles { tq, tk, wg };
    candidates(engine, shape).contains(&tiles).then_some(tiles)
}

fn to_choice(t: AttentionTiles) -> TileChoice {
    [t.tq, t.tk, t.wg, 0]
}

/// The candidates and each one's time on scratch Q, K and V of the shape (packed rows).
pub(super) fn measure(engine: &Engine, shape: &AttentionShape) -> Result<super::Timed> {
    let list = candidates(engine, shape);
    let choices: Vec<TileChoice> = list.iter().copied().map(to_choice).collect();
    if list.len() < 2 {
        return Ok((choices, Vec::new()));
    }
    let width = shape.heads * shape.head_dim;
    let q = engine.tensor("autotune Q", &[shape.batch * shape.nq * width])?;
    let kv = engine.tensor("autotune K, V", &[shape.batch * shape.nk * width])?;
    let o = engine.tensor("autotune O", &[shape.batch * shape.nq * width])?;
    let mut times = Vec::with_capacity(list.len());
    for tiles in list {
        let rows = crate::kernels::attention::View::rows(width);
        let d = Attention::new(shape.nq, shape.nk, shape.heads, shape.head_dim)
            .batched(shape.batch)
            .views(
                rows.batched(shape.nq * width),
                rows.batched(shape.nk * width),
                rows.batched(shape.nk * width),
                rows.batched(shape.nq * width),
            )
            .with_tiles(tiles)
            .build(
                engine,
                AttentionIo {
                    q: &q,
                    k: &kv,
                    v: &kv,
                    o: &o,
                },
            )?;
        times.push((to_choice(tiles), super::best_of_three(engine, &d)?));
    }
    Ok((choices, times))
}
