// Winograd F(4x4, 3x3)'s input transform (follows winograd_in.wgsl): the 6x6 patch d whose
// top-left pixel is (y0, x0) becomes V = Bᵀ d B with
//
//   Bᵀ = [4  0 -5  0  1  0]
//        [0 -4 -4  1  1  0]
//        [0  4 -4 -1  1  0]
//        [0 -2 -1  2  1  0]
//        [0  2 -1 -2  1  0]
//        [0  4  0 -5  0  1]

const TILE: u32 = 4u;

fn transform(base: u32, y0: i32, x0: i32, c: u32, at: u32, plane: u32) {
    // Bᵀ d, one column j at a time.
    // unroll j < 6
    let d0_{j} = pixel(base, y0, x0 + {j}, c);
    let d1_{j} = pixel(base, y0 + 1, x0 + {j}, c);
    let d2_{j} = pixel(base, y0 + 2, x0 + {j}, c);
    let d3_{j} = pixel(base, y0 + 3, x0 + {j}, c);
    let d4_{j} = pixel(base, y0 + 4, x0 + {j}, c);
    let d5_{j} = pixel(base, y0 + 5, x0 + {j}, c);
    let e0_{j} = 4.0 * d0_{j} - 5.0 * d2_{j} + d4_{j};
    let e1_{j} = -4.0 * d1_{j} - 4.0 * d2_{j} + d3_{j} + d4_{j};
    let e2_{j} = 4.0 * d1_{j} - 4.0 * d2_{j} - d3_{j} + d4_{j};
    let e3_{j} = -2.0 * d1_{j} - d2_{j} + 2.0 * d3_{j} + d4_{j};
    let e4_{j} = 2.0 * d1_{j} - d2_{j} - 2.0 * d3_{j} + d4_{j};
    let e5_{j} = 4.0 * d1_{j} - 5.0 * d3_{j} + d5_{j};
    // end unroll
    // (Bᵀ d) B, one row i at a time.
    // unroll i < 6
    store_v(({i}u * 6u + 0u) * plane + at, 4.0 * e{i}_0 - 5.0 * e{i}_2 + e{i}_4);
    store_v(({i}u * 6u + 1u) * plane + at, -4.0 * e{i}_1 - 4.0 * e{i}_2 + e{i}_3 + e{i}_4);
    store_v(({i}u * 6u + 2u) * plane + at, 4.0 * e{i}_1 - 4.0 * e{i}_2 - e{i}_3 + e{i}_4);
    store_v(({i}u * 6u + 3u) * plane + at, -2.0 * e{i}_1 - e{i}_2 + 2.0 * e{i}_3 + e{i}_4);
    store_v(({i}u * 6u + 4u) * plane + at, 2.0 * e{i}_1 - e{i}_2 - 2.0 * e{i}_3 + e{i}_4);
    store_v(({i}u * 6u + 5u) * plane + at, 4.0 * e{i}_1 - 5.0 * e{i}_3 + e{i}_5);
    // end unroll
}
