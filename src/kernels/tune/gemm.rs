//! The GEMMs' candidate tiles per adapter class, and their measurement.

use crate::error::Result;
use crate::gpu::{AdapterClass, Engine, GemmShape, TileChoice};
use crate::kernels::matmul::{BLayout, Matmul, MatmulIo, Tiles};

/// The candidates for `shape` on `engine`: the built-in rules' choice first, then the other
/// tiles its class runs well, each valid for the kernel the product takes there.
pub fn candidates(engine: &Engine, shape: &GemmShape) -> Vec<Tiles> {
    let layout = layout_of(shape);
    let rules = Tiles::for_problem(engine, layout, shape.m * shape.batch, shape.n);
    let tuning = engine.tuning();
    let tile = |tm, tn, wg_x, wg_y| Tiles { tm, tn, wg_x, wg_y };
    let lanes = tuning.subgroup_operands;
    let others: Vec<Tiles> = match tuning.class {
        // Up to four fetches of A per lane: 16-lane subgroups (llvmpipe at 512 bits) get 64 rows.
        _ if lanes > 0 && layout == BLayout::RowMajor && shape.n > 4 => {
            let mut list: Vec<Tiles> = [8, 16, 32, 4 * lanes]
                .into_iter()
                .map(|rows: u32| tile(rows.next_multiple_of(lanes), 8, lanes, 1))
                .collect();
            // Where a subgroup's 8 columns per lane would leave part of the last workgroup
            // idle (V2-99's Winograd products, 160-224 wide), one vec4 per lane.
            if !shape.n.is_multiple_of(8 * lanes as usize) {
                list.extend([tile(2 * lanes, 4, lanes, 1), tile(4 * lanes, 4, lanes, 1)]);
            }
            list
        }
        AdapterClass::Gpu => vec![
            tile(4, 4, 16, 16),
            tile(8, 8, 16, 16),
            tile(4, 8, 16, 16),
            tile(8, 4, 16, 16),
            tile(4, 4, 8, 8),
        ],
        AdapterClass::Llvmpipe | AdapterClass::Software => match layout {
            BLayout::RowMajor if shape.n > 4 => vec![tile(8, 8, 8, 4), tile(16, 8, 8, 4)],
            _ => Vec::new(),
        },
    };
    let mut list = vec![rules];
    for t in others {
        if !list.contains(&t) {
            list.push(t);
        }
    }
    list
}

/// A choice from a table, if it is one of today's candidates for `shape` (a table from an
/// older build, or edited by hand, cannot pick tiles the kernels were not tested with).
pub fn checked(engine: &Engine, shape: &GemmShape, choice: TileChoice) -> Option<Tiles> {
    let tiles = from_choice(choice);
    candidates(engine, shape).contains(&tiles).then_some(tiles)
}

fn to_choice(t: Tiles) -> TileChoice {
    [t.tm, t.tn, t.wg_x, t.wg_y]
}

fn from_choice([tm, tn, wg_x, wg_y]: TileChoice) -> Tiles {
    Tiles { tm, tn, wg_x, wg_y }
}

fn layout_of(shape: &GemmShape) -> BLayout {
    if shape.row_major_b {
        BLayout::RowMajor
    } else {
        BLayout::Transposed
    }
}

/// The candidates and, where there is more than one, each one's time on scratch operands of
/// the shape (one B shared by the batch, as a weight is; at most a binding's worth of rows).
pub(super) fn measure(engine: &Engine, shape: &GemmShape) -> Result<super::Timed> {
    let list = candidates(engine, shape);
    let choices: Vec<TileChoice> = list.iter().copied().map(to_choice).collect();
    if list.len() < 2 {
        return Ok((choices, Vec::new()));
    }
    let n4 = shape.n.next_multiple_of(4);
    let b_stride = if shape.row_major_b { n4 } else { shape.n };
    let (n, k, batch) = (shape.n, shape.k, shape.batch);
    // A product whose C is never stored (a head's hidden layer) or lives only as a texture may
    // be larger than one binding: it is timed on as many rows as fit one, which decides the
    // tiles as well (every row block does the same work).
    let limit = engine.limits().max_storage_buffer_binding_size as usize / 4;
    let widest = batch * k.max(n);
    let m = shape.m.min((limit / widest.max(1)).max(1));
    let a = engine.tensor("autotune A", &[batch * m * k])?;
    let b = engine.tensor("autotune B", &[k * n4])?;
    let c = engine.tensor("autotune C", &[batch * m * n])?;
    let mut times = Vec::with_capacity(list.len());
    for tiles in list {
        let d = Matmul::new(m, n, k)
            .b_layout(layout_of(shape))
            .b_stride(b_stride)
            .batched(batch, m * k, 0, m * n)
            .with_tiles(tiles)
            .build(engine, MatmulIo::new(&a, &b, &c))?;
        times.push((to_choice(tiles), super::best_of_three(engine, &d)?));
    }
    Ok((choices, times))
}
