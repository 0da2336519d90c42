// Winograd F(4x4, 3x3)'s output transform (follows winograd_out.wgsl): the 36 products of the
// tile at `at` become its 4x4 outputs from (y0, x0), Y = Aᵀ m A, with
//
//   Aᵀ = [1  1  1  1  1  0]
//        [0  1 -1  2 -2  0]
//        [0  1  1  4  4  0]
//        [0  1 -1  8 -8  1]

const TILE: u32 = 4u;

fn transform(at: u32, b: vec4<f32>, base: u32, y0: u32, x0: u32, c4: u32) {
    // Aᵀ m, one column j at a time.
    // unroll j < 6
    let m0_{j} = product(0u * 6u + {j}u, at);
    let m1_{j} = product(1u * 6u + {j}u, at);
    let m2_{j} = product(2u * 6u + {j}u, at);
    let m3_{j} = product(3u * 6u + {j}u, at);
    let m4_{j} = product(4u * 6u + {j}u, at);
    let m5_{j} = product(5u * 6u + {j}u, at);
    let g0_{j} = m0_{j} + m1_{j} + m2_{j} + m3_{j} + m4_{j};
    let g1_{j} = m1_{j} - m2_{j} + 2.0 * m3_{j} - 2.0 * m4_{j};
    let g2_{j} = m1_{j} + m2_{j} + 4.0 * m3_{j} + 4.0 * m4_{j};
    let g3_{j} = m1_{j} - m2_{j} + 8.0 * m3_{j} - 8.0 * m4_{j} + m5_{j};
    // end unroll
    // (Aᵀ m) A, one output row i at a time.
    // unroll i < 4
    put4(g{i}_0 + g{i}_1 + g{i}_2 + g{i}_3 + g{i}_4, b, base, y0 + {i}u, x0, c4);
    put4(g{i}_1 - g{i}_2 + 2.0 * g{i}_3 - 2.0 * g{i}_4, b, base, y0 + {i}u, x0 + 1u, c4);
    put4(g{i}_1 + g{i}_2 + 4.0 * g{i}_3 + 4.0 * g{i}_4, b, base, y0 + {i}u, x0 + 2u, c4);
    put4(g{i}_1 - g{i}_2 + 8.0 * g{i}_3 - 8.0 * g{i}_4 + g{i}_5, b, base, y0 + {i}u, x0 + 3u, c4);
    // end unroll
}
