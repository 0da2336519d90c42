// A strided convolution's input gradient from its columns, the second half of the GEMM path
// (ConvDataGrad::build_as_gemm): the first half multiplied dY by each tap of the mirrored
// weight (conv2d_repack.wgsl, FLAG_FLIP), giving cols = [taps, rows, in_c4 * 4] with
//   cols[t', q, ci] = sum over co of dy[q, co] * w[co, ci, ky, kx],  t' = (k-1-ky) * k + (k-1-kx)
// for the rows q of the chunk's images. Each invocation owns one input pixel and four input
// channels of those images and gathers the taps that reach it:
//   dx[b, iy, ix, ci] (+)= sum over (ky, kx) with iy + pad - ky = oy * stride and
//                          ix + pad - kx = ox * stride inside the output of cols[t', q(b, oy, ox), ci]
// so no two invocations write one element; FLAG_ACCUMULATE adds to what dx holds. At most
// k * k taps a pixel, far under llvmpipe's 65535 loop iterations.

struct Params {
    in_h: u32,
    in_w: u32,
    in_c4: u32,
    out_h: u32,
    out_w: u32,
    k: u32,
    stride: u32,
    pad: u32,
    first_image: u32,
    images: u32,
    flags: u32,
    _pad0: u32,
}

const WG: u32 = 64u; // spec

const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> cols: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dx: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let id = (wid.x + wid.y * nwg.x) * WG + lid;
    if (id >= p.images * p.in_h * p.in_w * p.in_c4) {
        return;
    }
    let ci4 = id % p.in_c4;
    let pix = id / p.in_c4;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let image = pix / (p.in_w * p.in_h);
    let rows = p.images * p.out_h * p.out_w;
    var acc = vec4<f32>(0.0);
    for (var ky = 0u; ky < p.k; ky++) {
        let oy = reaching_output(iy, p.pad, ky, p.stride, p.out_h);
        if (oy < 0) {
            continue;
        }
        for (var kx = 0u; kx < p.k; kx++) {
            let ox = reaching_output(ix, p.pad, kx, p.stride, p.out_w);
            if (ox < 0) {
                continue;
            }
            let mirrored = (p.k - 1u - ky) * p.k + (p.k - 1u - kx);
            let q = (image * p.out_h + u32(oy)) * p.out_w + u32(ox);
            acc += cols[(mirrored * rows + q) * p.in_c4 + ci4];
        }
    }
    let at = p.first_image * p.in_h * p.in_w * p.in_c4 + id;
    if (flag(FLAG_ACCUMULATE)) {
        dx[at] = dx[at] + acc;
    } else {
        dx[at] = acc;
    }
}
