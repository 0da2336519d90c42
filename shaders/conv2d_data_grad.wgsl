// A convolution's input gradient, for any stride (the 3x3 and 1x1 stride-2 convolutions that
// open ResNet's stages; stride 1 also runs as a forward convolution of the flipped weight):
//
//   dx[b, iy, ix, ci] (+)= sum over taps (ky, kx) with iy + pad - ky = oy * stride and
//                          ix + pad - kx = ox * stride inside the output, and over co, of
//                          dy[b, oy, ox, co] * w[ky, kx, ci, co]
//
// dy is [batch, out_h, out_w, out_c] with out_c a multiple of 4, w the forward layout
// [k, k, in_c4 * 4, out_c] (conv2d_repack.wgsl), dx [batch, in_h, in_w, in_c4 * 4]. Each
// invocation owns one input pixel and four input channels and gathers, so no two write the same
// element; FLAG_ACCUMULATE adds to what dx holds (a residual block's input gradient, which its
// shortcut already wrote). Loops run at most k * k * out_c / 4 times, far under llvmpipe's
// 65535.

struct Params {
    in_h: u32,
    in_w: u32,
    in_c4: u32,
    out_h: u32,
    out_w: u32,
    out_c4: u32,
    k: u32,
    stride: u32,
    pad: u32,
    batch: u32,
    flags: u32,
    _pad0: u32,
}

const WG: u32 = 64u; // spec

const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dy: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> dx: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let id = (wid.x + wid.y * nwg.x) * WG + lid;
    let pixels = p.batch * p.in_h * p.in_w;
    if (id >= pixels * p.in_c4) {
        return;
    }
    let ci4 = id % p.in_c4;
    let pix = id / p.in_c4;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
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
            let dy_row = ((b * p.out_h + u32(oy)) * p.out_w + u32(ox)) * p.out_c4;
            let w_row = ((ky * p.k + kx) * p.in_c4 + ci4) * 4u * p.out_c4;
            for (var co4 = 0u; co4 < p.out_c4; co4++) {
                let g = dy[dy_row + co4];
                acc += vec4<f32>(
                    dot(g, w[w_row + co4]),
                    dot(g, w[w_row + p.out_c4 + co4]),
                    dot(g, w[w_row + 2u * p.out_c4 + co4]),
                    dot(g, w[w_row + 3u * p.out_c4 + co4]),
                );
            }
        }
    }
    if (flag(FLAG_ACCUMULATE)) {
        dx[id] = dx[id] + acc;
    } else {
        dx[id] = acc;
    }
}
