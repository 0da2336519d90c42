// Winograd F(2x2, 3x3)'s output transform (follows winograd_out.wgsl): the 16 products of the
// tile at `at` become its 2x2 outputs from (y0, x0), Y = Aᵀ m A, with
//
//   Aᵀ = [1  1  1  0]
//        [0  1 -1 -1]

const TILE: u32 = 2u;

fn transform(at: u32, b: vec4<f32>, base: u32, y0: u32, x0: u32, c4: u32) {
    // Aᵀ m, one column j at a time.
    // unroll j < 4
    let m0_{j} = product(0u * 4u + {j}u, at);
    let m1_{j} = product(1u * 4u + {j}u, at);
    let m2_{j} = product(2u * 4u + {j}u, at);
    let m3_{j} = product(3u * 4u + {j}u, at);
    let g0_{j} = m0_{j} + m1_{j} + m2_{j};
    let g1_{j} = m1_{j} - m2_{j} - m3_{j};
    // end unroll
    // (Aᵀ m) A, one output row i at a time.
    // unroll i < 2
    put4(g{i}_0 + g{i}_1 + g{i}_2, b, base, y0 + {i}u, x0, c4);
    put4(g{i}_1 - g{i}_2 - g{i}_3, b, base, y0 + {i}u, x0 + 1u, c4);
    // end unroll
}
