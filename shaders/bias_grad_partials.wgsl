// The first pass of a wide bias gradient (bias_grad.wgsl adds the partials up): each
// invocation sums one block of BLOCK_ROWS rows of dY for four neighbouring columns,
//   partial[block, n] = sum over rows [block * BLOCK_ROWS, ..) of a[row, n],
// so that a 256-wide layer's 8192 rows are 64 x 128 short walks instead of 256 long ones.
// Neighbouring invocations read neighbouring vec4s of a row. The walks are BLOCK_ROWS long,
// far under the 65535 iterations llvmpipe allows a loop.

struct Params {
    m: u32,
    n4: u32,
    lda4: u32,
    blocks: u32,
}

const WG: u32 = 64u; // spec
const BLOCK_ROWS: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> partial: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c4 = gid.x;
    let block = gid.y;
    if (c4 >= p.n4 || block >= p.blocks) {
        return;
    }
    let first = block * BLOCK_ROWS;
    let last = min(first + BLOCK_ROWS, p.m);
    var sum = vec4<f32>(0.0);
    for (var row = first; row < last; row = row + 1u) {
        sum = sum + a[row * p.lda4 + c4];
    }
    partial[block * p.n4 + c4] = sum;
}
