//! A ViT's positional table resized to the patch grid of the configured input, on the CPU in
//! f64 at load, as DINOv2's `interpolate_pos_encoding` does it in PyTorch: the square grid's
//! rows resized bicubically (`mode="bicubic"`, `align_corners=False`, cubic coefficient -0.75)
//! with the scale factors `(n + 0.1) / side` given to `interpolate`, the class row kept, and the
//! table used as it is when the grid is the table's own square.
//!
//! With a scale factor given, PyTorch maps output index `o` to the source coordinate
//! `(o + 0.5) / scale - 0.5` using the factor itself, not `in / out`: 37 rows resized to 16 read
//! 37 / 16.1 rows per output row, not 37 / 16. Taps outside the grid repeat the border.
//!
//! In f64 this equals PyTorch's own interpolation of the table in float64 to 1e-13; the
//! official model interpolates in float32 at every forward pass, where the source coordinate's
//! rounding alone moves values by up to 1.1e-5 (a 37x37 table of unit-variance values to
//! 16x64).

/// The offset DINOv2 adds to the patch counts ("interpolate_offset").
const OFFSET: f64 = 0.1;
/// PyTorch's bicubic coefficient.
const A: f64 = -0.75;

/// The four cubic-convolution weights for a fractional position `t` in [0, 1).
fn cubic_weights(t: f64) -> [f64; 4] {
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// For each output index along an axis of `input` source rows resized to `output` with
/// scale factor `scale`: the first of its four source taps and their weights.
fn taps(input: usize, output: usize, scale: f64) -> Vec<([usize; 4], [f64; 4])> {
    (0..output)
        .map(|o| {
            let real = (o as f64 + 0.5) / scale - 0.5;
            let base = real.floor();
            let weights = cubic_weights(real - base);
            let clamp = |i: f64| i.clamp(0.0, (input - 1) as f64) as usize;
            let idx = [
                clamp(base - 1.0),
                clamp(base),
                clamp(base + 1.0),
                clamp(base + 2.0),
            ];
            (idx, weights)
        })
        .collect()
}

/// The side of the square grid of a `[1 + side * side, dim]` table, if it is one.
pub fn grid_side(rows: usize) -> Option<usize> {
    let n = rows.checked_sub(1)?;
    let side = n.isqrt();
    (side > 0 && side * side == n).then_some(side)
}

/// `table` (`[1 + side * side, dim]`: the class row, then the grid row-major) for a
/// `rows x cols` patch grid: `[1 + rows * cols, dim]`.
pub fn resize(table: &[f32], side: usize, dim: usize, (rows, cols): (usize, usize)) -> Vec<f32> {
    assert_eq!(table.len(), (1 + side * side) * dim, "a square table");
    if rows == side && cols == side {
        return table.to_vec();
    }
    let grid = &table[dim..];
    let scale = |n: usize| (n as f64 + OFFSET) / side as f64;
    let (ty, tx) = (taps(side, rows, scale(rows)), taps(side, cols, scale(cols)));
    let mut out = Vec::with_capacity((1 + rows * cols) * dim);
    out.extend_from_slice(&table[..dim]);
    let mut line = vec![0.0f64; dim];
    for (ys, wy) in &ty {
        for (xs, wx) in &tx {
            line.iter_mut().for_each(|v| *v = 0.0);
            // Along x within each of the four source rows, then across the rows, as PyTorch.
            for (&y, &wyk) in ys.iter().zip(wy) {
                for (c, acc) in line.iter_mut().enumerate() {
                    let row = &grid[y * side * dim..];
                    let across: f64 = xs
                        .iter()
                        .zip(wx)
                        .map(|(&x, &w)| w * f64::from(row[x * dim + c]))
                        .sum();
                    *acc += wyk * across;
                }
            }
            out.extend(line.iter().map(|&v| v as f32));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_interpolate_at_the_knots() {
        for t in [0.0, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{t}: {w:?}");
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn the_own_square_is_kept_and_a_constant_stays_constant() {
        let side = 5;
        let table: Vec<f32> = (0..(1 + side * side) * 2).map(|i| i as f32).collect();
        assert_eq!(resize(&table, side, 2, (5, 5)), table);
        let flat = vec![3.5f32; (1 + side * side) * 2];
        let out = resize(&flat, side, 2, (3, 8));
        assert_eq!(out.len(), (1 + 24) * 2);
        assert!(out.iter().all(|v| (v - 3.5).abs() < 1e-6), "{out:?}");
        assert_eq!(grid_side(1370), Some(37));
        assert_eq!(grid_side(1369), None);
    }
}
