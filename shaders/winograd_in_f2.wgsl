// Winograd F(2x2, 3x3)'s input transform (follows winograd_in.wgsl): the 4x4 patch d whose
// top-left pixel is (y0, x0) becomes V = Bᵀ d B with
//
//   Bᵀ = [1  0 -1  0]
//        [0  1  1  0]
//        [0 -1  1  0]
//        [0  1  0 -1]
//
// Only additions and subtractions: V is exact up to one rounding per term, which is why the
// deep V2-99 keeps PyTorch's float32 accuracy with it where F(4x4) does not.

const TILE: u32 = 2u;

fn transform(base: u32, y0: i32, x0: i32, c: u32, at: u32, plane: u32) {
    // Bᵀ d, one column j at a time.
    // unroll j < 4
    let d0_{j} = pixel(base, y0, x0 + {j}, c);
    let d1_{j} = pixel(base, y0 + 1, x0 + {j}, c);
    let d2_{j} = pixel(base, y0 + 2, x0 + {j}, c);
    let d3_{j} = pixel(base, y0 + 3, x0 + {j}, c);
    let e0_{j} = d0_{j} - d2_{j};
    let e1_{j} = d1_{j} + d2_{j};
    let e2_{j} = d2_{j} - d1_{j};
    let e3_{j} = d1_{j} - d3_{j};
    // end unroll
    // (Bᵀ d) B, one row i at a time.
    // unroll i < 4
    store_v(({i}u * 4u + 0u) * plane + at, e{i}_0 - e{i}_2);
    store_v(({i}u * 4u + 1u) * plane + at, e{i}_1 + e{i}_2);
    store_v(({i}u * 4u + 2u) * plane + at, e{i}_2 - e{i}_1);
    store_v(({i}u * 4u + 3u) * plane + at, e{i}_1 - e{i}_3);
    // end unroll
}
