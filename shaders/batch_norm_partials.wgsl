// The per-channel sums of training-mode BatchNorm over one view's rows (batch * height * width
// pixels of a channels-last tensor), in blocks: partials[block, 0 | 1, c4] for the rows
// [block * block_rows, (block + 1) * block_rows). What is summed (`mode`):
//   0: x                          (the batch mean's numerator)
//   1: (x - mean)^2               (the biased variance's, with the mean already known: two
//                                  passes, as a one-pass sum of squares loses digits)
//   2: dy and dy * (x - mean)     (the backward's two reductions)
// stats holds mean[c] at 0 and invstd[c] at `channels` (batch_norm_finalize.wgsl writes it).
// Neighbouring invocations read neighbouring vec4s of a row. block_rows stays far under the
// 65535 iterations llvmpipe allows a loop.

struct Params {
    rows: u32,
    c4: u32,
    block_rows: u32,
    mode: u32,
}

const WG_X: u32 = 16u; // spec
const WG_Y: u32 = 4u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> dy: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> stats: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> partials: array<vec4<f32>>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let block = gid.y;
    let first = block * p.block_rows;
    if ((c >= p.c4) | (first >= p.rows)) {
        return;
    }
    let last = min(first + p.block_rows, p.rows);
    var mean = vec4<f32>(0.0);
    if (p.mode != 0u) {
        mean = stats[c];
    }
    var a = vec4<f32>(0.0);
    var b = vec4<f32>(0.0);
    for (var r = first; r < last; r++) {
        let v = x[r * p.c4 + c];
        if (p.mode == 0u) {
            a += v;
        } else if (p.mode == 1u) {
            let d = v - mean;
            a += d * d;
        } else {
            let g = dy[r * p.c4 + c];
            a += g;
            b += g * (v - mean);
        }
    }
    partials[(block * 2u) * p.c4 + c] = a;
    partials[(block * 2u + 1u) * p.c4 + c] = b;
}
