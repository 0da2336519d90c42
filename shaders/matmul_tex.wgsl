// C = A·B with both operands read through texture mirrors (see src/gpu/tensor.rs: vec4 i of a
// tensor is texel (i % MIRROR_WIDTH, i / MIRROR_WIDTH)):
//
//   C[m, n] = sum_k A[m, k] * B[k, n]  (+ bias[n]) (+ R[m, n]) (ReLU)      -- B is [K, N]
//
// R is an optional addend with C's row stride (per problem: r_batch, 0 to share one). A may be a
// strided view and C a strided view of a wider buffer. K must be a multiple of 4 and B's rows
// are whole vec4s (zero-padded past N when N is not a multiple of 4); the scalar kernel covers
// the rest.
//
// Each invocation owns TM rows by TN4 vec4 columns of C, held in separate variables (the
// `// unroll` blocks of src/gpu/shader.rs): an indexed accumulator array would live in scratch
// memory on lavapipe. Per group of 4 k, it fetches TM texels of A and 4 * TN4 of B for
// 4 * TM * TN4 vec4 multiply-adds. The uniform, B's binding and the epilogue are in
// matmul_epilogue.wgsl, which follows this file in the kernel's source.

const TM: u32 = 16u; // spec
const TN4: u32 = 2u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 4u; // spec
const ROW_PARTIALS: u32 = 0u; // spec

@group(0) @binding(1) var a_tex: texture_2d<f32>;

fn texel_a(i: u32) -> vec4<f32> {
    return textureLoad(a_tex, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT), 0);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * TM;
    let col40 = gid.x * TN4;
    let k4 = p.k / 4u;
    let n4 = (p.n + 3u) / 4u;
    let bs = p.b_stride4;
    if (row0 >= p.m || col40 >= n4) {
        return;
    }
    let a0 = p.a_offset + gid.z * p.a_batch;
    let b0 = gid.z * p.b_batch;
    // unroll i < TM
    let a_row{i} = a0 + min(row0 + {i}u, p.m - 1u) * p.a_stride;
    // unroll j < TN4
    var acc{i}_{j} = vec4<f32>(0.0);
    // end unroll
    // end unroll
    // unroll j < TN4
    let b_col{j} = b0 + min(col40 + {j}u, n4 - 1u);
    // end unroll
    for (var kk = 0u; kk < k4; kk++) {
        let b_row = kk * 4u * bs;
        // unroll j < TN4
        let w0_{j} = texel_b(b_row + b_col{j});
        let w1_{j} = texel_b(b_row + bs + b_col{j});
        let w2_{j} = texel_b(b_row + 2u * bs + b_col{j});
        let w3_{j} = texel_b(b_row + 3u * bs + b_col{j});
        // end unroll
        // unroll i < TM
        let x{i} = texel_a(a_row{i} + kk);
        // unroll j < TN4
        acc{i}_{j} += x{i}.x * w0_{j};
        acc{i}_{j} += x{i}.y * w1_{j};
        acc{i}_{j} += x{i}.z * w2_{j};
        acc{i}_{j} += x{i}.w * w3_{j};
        // end unroll
        // end unroll
    }
    // unroll j < TN4
    let bias{j} = bias4(col40 + {j}u);
    // end unroll
    // unroll i < TM
    // unroll j < TN4
    let out{i}_{j} = put4(acc{i}_{j}, bias{j}, row0 + {i}u, col40 + {j}u, gid.z);
    // end unroll
    // end unroll
    // unroll q < ROW_PARTIALS
    // unroll j < TN4
    let hw{j} = head_weight4(col40 + {j}u);
    // end unroll
    // unroll i < TM
    var part{i} = 0.0;
    // unroll j < TN4
    part{i} += dot(out{i}_{j}, hw{j});
    // end unroll
    if (row0 + {i}u < p.m) {
        partials[(gid.z * p.m + row0 + {i}u) * p.partial_stride + gid.x] = part{i};
    }
    // end unroll
    // end unroll
}
