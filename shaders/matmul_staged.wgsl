// if STAGE_F16
enable f16;
// end if
// C = A·B for GPUs, with operand tiles staged through workgroup memory:
//
//   C[m, n] = sum_k A[m, k] * B[k, n]  (+ bias[n]) (+ R[m, n]) (ReLU or GELU)   -- B is [K, N]
//
// the same product, views, batches and epilogue as matmul_tex.wgsl (matmul_epilogue.wgsl follows
// this file in the kernel's source). A is read from its storage buffer, not a texture mirror, so
// an activation needs no buffer-to-texture copy before it is multiplied; B (usually a frozen
// weight mirror) is read through its texture.
//
// Invocation (x, y) of a workgroup owns the same TM rows by TN4 vec4 columns of C as in the
// register kernel (partials included), so the grid and the row-partial layout are the same. Per
// step the workgroup loads a WG_Y * TM x 4 * BK4 tile of A and a 4 * BK4 x WG_X * TN4 vec4 tile
// of B into workgroup memory, each element once (coalesced across invocations), and every
// invocation then multiplies from there: a B vec4 serves TM rows and an A value 4 * TN4 columns.
// K past its end and rows past M load as zeros or clamped copies whose outputs are not stored.
//
// With STAGE_F16 (SHADER_F16, f16 weights) the tiles are held as f16 (half the workgroup
// memory and traffic) and each group of four products is summed in f16, the running sums in f32.
// Inputs beyond f16's range are clamped to +-65504 on staging.
//
// With A_PARTS = 3 A is split along K into three tensors, as in matmul_tex.wgsl; each element
// of an A tile is loaded from the part its column falls in.

const TM: u32 = 4u; // spec
const TN4: u32 = 1u; // spec
const WG_X: u32 = 16u; // spec
const WG_Y: u32 = 16u; // spec
const BK4: u32 = 4u; // spec
const ROW_PARTIALS: bool = false; // spec
const STAGE_F16: bool = false; // spec
const A_PARTS: u32 = 1u; // spec
const EXTRA_A_PARTS: u32 = A_PARTS - 1u;

const THREADS: u32 = WG_X * WG_Y;
const TILE_N4: u32 = WG_X * TN4;
const A_TILE: u32 = WG_Y * TM * BK4;
const B_TILE: u32 = 4u * BK4 * TILE_N4;

@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
// if EXTRA_A_PARTS
@group(0) @binding(6) var<storage, read> a1: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> a2: array<vec4<f32>>;
// end if

// vec4 kq of row `row` of A for problem `problem`, from whichever part holds it.
fn load_a(row: u32, kq: u32, problem: u32) -> vec4<f32> {
    // if EXTRA_A_PARTS
    let start1 = a_part_k4_start(1u);
    let start2 = a_part_k4_start(2u);
    if (kq >= start2) {
        return a2[row * p.a2_stride + kq - start2];
    }
    if (kq >= start1) {
        return a1[row * p.a1_stride + kq - start1];
    }
    // end if
    return a[a_part_base(0u, problem) + row * p.a_stride + kq];
}

// if !STAGE_F16
alias stage4 = vec4<f32>;

fn staged(v: vec4<f32>) -> vec4<f32> {
    return v;
}

// x[0] * w0 + .. + x[3] * w3 added to acc one product at a time, as the register kernel does.
fn step4(acc: vec4<f32>, x: vec4<f32>, w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32>) -> vec4<f32> {
    return (((acc + x.x * w0) + x.y * w1) + x.z * w2) + x.w * w3;
}
// else
alias stage4 = vec4<f16>;

fn staged(v: vec4<f32>) -> vec4<f16> {
    return vec4<f16>(clamp(v, vec4<f32>(-65504.0), vec4<f32>(65504.0)));
}

fn step4(acc: vec4<f32>, x: vec4<f16>, w0: vec4<f16>, w1: vec4<f16>, w2: vec4<f16>, w3: vec4<f16>) -> vec4<f32> {
    return acc + vec4<f32>((x.x * w0 + x.y * w1) + (x.z * w2 + x.w * w3));
}
// end if

var<workgroup> a_tile: array<stage4, A_TILE>;
var<workgroup> b_tile: array<stage4, B_TILE>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let k4 = p.k / 4u;
    let n4 = (p.n + 3u) / 4u;
    let bs = p.b_stride;
    let z = wid.z;
    let tile_row0 = wid.y * WG_Y * TM;
    let tile_col40 = wid.x * TILE_N4;
    let b0 = z * p.b_batch;
    let my_row = lid.y * TM;
    let my_col4 = lid.x * TN4;
    // unroll i < TM
    // unroll j < TN4
    var acc{i}_{j} = vec4<f32>(0.0);
    // end unroll
    // end unroll
    // Every invocation runs every step (the bounds are uniform), so all reach the barriers.
    for (var k0 = 0u; k0 < k4; k0 += BK4) {
        for (var t = li; t < A_TILE; t += THREADS) {
            let row = min(tile_row0 + t / BK4, p.m - 1u);
            let kq = k0 + t % BK4;
            let v = load_a(row, min(kq, k4 - 1u), z);
            a_tile[t] = staged(select(vec4<f32>(0.0), v, kq < k4));
        }
        for (var t = li; t < B_TILE; t += THREADS) {
            let kk = k0 * 4u + t / TILE_N4;
            let col4 = min(tile_col40 + t % TILE_N4, n4 - 1u);
            let v = texel_b(b0 + min(kk, p.k - 1u) * bs + col4);
            b_tile[t] = staged(select(vec4<f32>(0.0), v, kk < p.k));
        }
        workgroupBarrier();
        for (var q = 0u; q < BK4; q++) {
            let b_row = q * 4u * TILE_N4 + my_col4;
            // unroll j < TN4
            let w0_{j} = b_tile[b_row + {j}u];
            let w1_{j} = b_tile[b_row + TILE_N4 + {j}u];
            let w2_{j} = b_tile[b_row + 2u * TILE_N4 + {j}u];
            let w3_{j} = b_tile[b_row + 3u * TILE_N4 + {j}u];
            // end unroll
            // unroll i < TM
            let x{i} = a_tile[(my_row + {i}u) * BK4 + q];
            // unroll j < TN4
            acc{i}_{j} = step4(acc{i}_{j}, x{i}, w0_{j}, w1_{j}, w2_{j}, w3_{j});
            // end unroll
            // end unroll
        }
        workgroupBarrier();
    }
    let row0 = tile_row0 + my_row;
    let col40 = tile_col40 + my_col4;
    // unroll j < TN4
    let bias{j} = bias4(col40 + {j}u);
    // end unroll
    // unroll i < TM
    // unroll j < TN4
    let out{i}_{j} = put4(acc{i}_{j}, bias{j}, row0 + {i}u, col40 + {j}u, z);
    // end unroll
    // end unroll
    // if ROW_PARTIALS
    let partial_col = wid.x * WG_X + lid.x;
    // unroll j < TN4
    let hw{j} = head_weight4(col40 + {j}u);
    // end unroll
    // unroll i < TM
    var part{i} = 0.0;
    // unroll j < TN4
    part{i} += dot(out{i}_{j}, hw{j});
    // end unroll
    if ((row0 + {i}u < p.m) & (col40 < n4)) {
        partials[(z * p.m + row0 + {i}u) * p.partial_stride + partial_col] = part{i};
    }
    // end unroll
    // end if
}
