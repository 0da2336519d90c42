// The texture GEMM of matmul_tex.wgsl with A shared across a subgroup: C = A·B (+ bias) (+ R)
// (activation), same uniform, bindings and epilogue (matmul_epilogue.wgsl follows this file).
//
// In matmul_tex.wgsl every invocation of a subgroup fetches the same TM texels of A per group of
// 4 k: the lanes own different columns of C, not different rows. Here lane l of a subgroup of SG
// fetches rows l, l + SG, ... of the workgroup's TM rows and the subgroup broadcasts them, so A
// costs TM / SG fetches per group of 4 k instead of TM. On llvmpipe a broadcast from a constant
// lane is a register shuffle, a texel fetch an address computation, a bounds check and a gather.
//
// All invocations of a workgroup share its TM rows (WG_Y = 1, rows from the workgroup id), so
// the lanes agree on what they broadcast whichever invocations the device groups into a
// subgroup; no invocation leaves early, because a broadcast reads every lane.

const TM: u32 = 16u; // spec
const TN4: u32 = 2u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 1u; // spec
const SG: u32 = 8u; // spec
const TMS: u32 = 2u; // spec
const ROW_PARTIALS: u32 = 0u; // spec

@group(0) @binding(1) var a_tex: texture_2d<f32>;

fn texel_a(i: u32) -> vec4<f32> {
    return textureLoad(a_tex, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT), 0);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wid.y * TM;
    let col40 = gid.x * TN4;
    let k4 = p.k / 4u;
    let n4 = (p.n + 3u) / 4u;
    let bs = p.b_stride4;
    let a0 = p.a_offset + gid.z * p.a_batch;
    let b0 = gid.z * p.b_batch;
    // unroll r < TMS
    let a_row{r} = a0 + min(row0 + {r}u * SG + lane, p.m - 1u) * p.a_stride;
    // unroll l < SG
    // unroll j < TN4
    var acc{r}_{l}_{j} = vec4<f32>(0.0);
    // end unroll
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
        // unroll r < TMS
        let xs{r} = texel_a(a_row{r} + kk);
        // unroll l < SG
        let x{r}_{l} = subgroupBroadcast(xs{r}, {l}u);
        // unroll j < TN4
        acc{r}_{l}_{j} += x{r}_{l}.x * w0_{j};
        acc{r}_{l}_{j} += x{r}_{l}.y * w1_{j};
        acc{r}_{l}_{j} += x{r}_{l}.z * w2_{j};
        acc{r}_{l}_{j} += x{r}_{l}.w * w3_{j};
        // end unroll
        // end unroll
        // end unroll
    }
    // unroll j < TN4
    let bias{j} = bias4(col40 + {j}u);
    // end unroll
    // unroll r < TMS
    // unroll l < SG
    // unroll j < TN4
    let out{r}_{l}_{j} = put4(acc{r}_{l}_{j}, bias{j}, row0 + {r}u * SG + {l}u, col40 + {j}u, gid.z);
    // end unroll
    // end unroll
    // end unroll
    // unroll q < ROW_PARTIALS
    // unroll j < TN4
    let hw{j} = head_weight4(col40 + {j}u);
    // end unroll
    // unroll r < TMS
    // unroll l < SG
    var part{r}_{l} = 0.0;
    // unroll j < TN4
    part{r}_{l} += dot(out{r}_{l}_{j}, hw{j});
    // end unroll
    if (row0 + {r}u * SG + {l}u < p.m) {
        partials[(gid.z * p.m + row0 + {r}u * SG + {l}u) * p.partial_stride + gid.x] = part{r}_{l};
    }
    // end unroll
    // end unroll
    // end unroll
}
