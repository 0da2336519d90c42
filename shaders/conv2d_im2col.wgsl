// The im2col matrix of a chunk of a convolution's output pixels, for its weight gradient as a
// GEMM (kernels::conv2d::ConvWeightGrad::build_as_gemm):
//
//   cols[r, tap * in_c4 + ci4] = x[b, oy * stride - pad + ky, ox * stride - pad + kx, ci4]
//
// for output pixel q = q_start + r = (b, oy, ox), tap = ky * k + kx, in vec4s of channels;
// taps outside the image and the padding rows rows <= r < out_rows are zero.

struct Params {
    in_h: u32,
    in_w: u32,
    in_c4: u32,
    out_h: u32,
    out_w: u32,
    k: u32,
    stride: u32,
    pad: u32,
    q_start: u32,
    rows: u32,
    out_rows: u32,
    _pad0: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> cols: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    let width = p.k * p.k * p.in_c4;
    if (i >= p.out_rows * width) {
        return;
    }
    let r = i / width;
    let within = i % width;
    let tap = within / p.in_c4;
    let ci4 = within % p.in_c4;
    let q = p.q_start + r;
    let plane = p.out_h * p.out_w;
    let at_plane = q % plane;
    let iy = i32((at_plane / p.out_w) * p.stride + tap / p.k) - i32(p.pad);
    let ix = i32((at_plane % p.out_w) * p.stride + tap % p.k) - i32(p.pad);
    let inside = (r < p.rows) & (iy >= 0) & (iy < i32(p.in_h)) & (ix >= 0) & (ix < i32(p.in_w));
    let at = select(0u, (((q / plane) * p.in_h + u32(iy)) * p.in_w + u32(ix)) * p.in_c4 + ci4, inside);
    cols[i] = select(vec4<f32>(0.0), x[at], inside);
}
