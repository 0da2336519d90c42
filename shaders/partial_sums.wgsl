// Finishes N -> 1 layers whose dot products were split across column tiles (matmul_tex.wgsl with
// ROW_PARTIALS): for each row and each group g of `group` consecutive partials,
//
//   out[out_offset + g * out_stride + row] = bias[g] + sum_t partials[row * stride + g * group + t]
//
// One invocation per (row, group); `groups` is the grid's y.

struct Params {
    rows: u32,
    stride: u32,
    group: u32,
    out_stride: u32,
    out_offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> partials: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x;
    let g = gid.y;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.stride + g * p.group;
    var sum = 0.0;
    for (var t = 0u; t < p.group; t++) {
        sum += partials[base + t];
    }
    out[p.out_offset + g * p.out_stride + row] = bias[g] + sum;
}
