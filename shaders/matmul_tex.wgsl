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
// memory on lavapipe. Per group of 4 k it needs TM texels of A and 4 * TN4 of B for
// 4 * TM * TN4 vec4 multiply-adds. The uniform, B's binding and the epilogue are in
// matmul_epilogue.wgsl, which follows this file in the kernel's source.
//
// The lanes of a subgroup own different columns of C, so they all need the same rows of A.
// With SHARED (llvmpipe with subgroups, kernel `matmul_tex_sg`) lane l of a subgroup of SG
// fetches rows l, l + SG, ... of the invocation's TM and subgroupBroadcast hands each to every
// lane: TMS = TM / SG fetches of A per group of 4 k instead of TM (on llvmpipe a broadcast from
// a constant lane is a register shuffle, a texel fetch an address computation, a bounds check
// and a gather for every lane). All invocations of such a workgroup share its rows (WG_Y = 1),
// so the lanes agree on what they broadcast, and none leaves early, because a broadcast reads
// every lane. Without it (SG = 1, TMS = TM) each invocation fetches its rows itself.
//
// With A_PARTS = 3 (the `_split` kernels) A is the concatenation along K of three tensors that
// are never concatenated in memory (VoVNet's OSA projection over its block input and its convs'
// outputs): K columns [0, k1_start) come from the first, [k1_start, k2_start) from the second,
// the rest from the third, each a packed tensor of its own width (a1_stride, a2_stride) after
// the first's view. Each part has its own K loop, so one product sums all of K once instead of
// one accumulating product per part reading and rewriting C.

const TM: u32 = 16u; // spec
const TN4: u32 = 2u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 4u; // spec
const ROW_PARTIALS: bool = false; // spec
const SG: u32 = 1u; // spec
const TMS: u32 = 16u; // spec
const SHARED: bool = false; // spec
const A_PARTS: u32 = 1u; // spec
const EXTRA_A_PARTS: u32 = A_PARTS - 1u;

// mirror 1 a_tex texel_a0
// if EXTRA_A_PARTS
// mirror 6 a1_tex texel_a1
// mirror 7 a2_tex texel_a2
// end if

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    // if SHARED
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    // if !SHARED
    let lane = 0u;
    // end if
    let row0 = gid.y * TM;
    let col40 = gid.x * TN4;
    let k4 = p.k / 4u;
    let n4 = (p.n + 3u) / 4u;
    let bs = p.b_stride;
    // if !SHARED
    if ((row0 >= p.m) | (col40 >= n4)) {
        return;
    }
    // end if
    // unroll r < TMS
    let m_row{r} = min(row0 + {r}u * SG + lane, p.m - 1u);
    // unroll l < SG
    // unroll j < TN4
    var acc{r}_{l}_{j} = vec4<f32>(0.0);
    // end unroll
    // end unroll
    // end unroll
    let b0 = gid.z * p.b_batch;
    // unroll j < TN4
    let b_col{j} = b0 + min(col40 + {j}u, n4 - 1u);
    // end unroll
    // unroll q < A_PARTS
    // Rows of part q are indexed by the global kk: the start is taken off each row's base
    // (wrapping u32 arithmetic, undone by adding kk).
    let k4_start{q} = a_part_k4_start({q}u);
    // unroll r < TMS
    let a_row{q}_{r} = a_part_base({q}u, gid.z) + m_row{r} * a_part_stride({q}u) - k4_start{q};
    // end unroll
    for (var kk = k4_start{q}; kk < a_part_k4_end({q}u, k4); kk++) {
        let b_row = kk * 4u * bs;
        // unroll j < TN4
        let w0_{j} = texel_b(b_row + b_col{j});
        let w1_{j} = texel_b(b_row + bs + b_col{j});
        let w2_{j} = texel_b(b_row + 2u * bs + b_col{j});
        let w3_{j} = texel_b(b_row + 3u * bs + b_col{j});
        // end unroll
        // unroll r < TMS
        let xs{r} = texel_a{q}(a_row{q}_{r} + kk);
        // unroll l < SG
        // if SHARED
        let x{r}_{l} = subgroupBroadcast(xs{r}, {l}u);
        // else
        let x{r}_{l} = xs{r};
        // end if
        // unroll j < TN4
        acc{r}_{l}_{j} += x{r}_{l}.x * w0_{j};
        acc{r}_{l}_{j} += x{r}_{l}.y * w1_{j};
        acc{r}_{l}_{j} += x{r}_{l}.z * w2_{j};
        acc{r}_{l}_{j} += x{r}_{l}.w * w3_{j};
        // end unroll
        // end unroll
        // end unroll
    }
    // end unroll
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
    // if ROW_PARTIALS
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
    // end if
}
