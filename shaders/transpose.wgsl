// out[c * out_rows + r] = src[offset + r * stride + c] for r < rows, c < cols, and 0 for
// rows <= r < out_rows: a gradient's rows turned into columns, so that a weight gradient
// dYᵀ·X runs as a forward GEMM over the forward's tiles (the reduction over the batch's rows
// becomes the GEMM's inner dimension). A chunk of rows starts at `offset`; the zero rows pad
// it to a whole number of the GEMM's vec4s (its other operand's padding rows are zero too,
// and an arena's stale bits could be NaN). One invocation per element, a 16x16 tile of them
// per workgroup.

struct Params {
    rows: u32,
    cols: u32,
    stride: u32,
    offset: u32,
    out_rows: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 16u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, WG, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x;
    let c = gid.y;
    if ((r >= p.out_rows) | (c >= p.cols)) {
        return;
    }
    var v = 0.0;
    if (r < p.rows) {
        v = src[p.offset + r * p.stride + c];
    }
    out[c * p.out_rows + r] = v;
}
