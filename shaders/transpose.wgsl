// out[c * rows + r] = src[r * stride + c] for r < rows, c < cols: a gradient's rows turned
// into columns, so that a weight gradient dYᵀ·X runs as a forward GEMM over the forward's
// tiles (the reduction over the batch's rows becomes the GEMM's inner dimension). One
// invocation per element, a 16x16 tile of them per workgroup.

struct Params {
    rows: u32,
    cols: u32,
    stride: u32,
    _pad0: u32,
}

const WG: u32 = 16u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, WG, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x;
    let c = gid.y;
    if ((r >= p.rows) | (c >= p.cols)) {
        return;
    }
    out[c * p.rows + r] = src[r * p.stride + c];
}
