// A convolution's weight gradient, written in PyTorch's [out_c, in_c, k, k] order at float
// `offset` of a gradient page:
//
//   dw[co, ci, ky, kx] (+)= sum over output pixels q = (b, oy, ox) in [q_start, q_start + q_len)
//                           of dy[q, co] * x[b, oy * stride - pad + ky, ox * stride - pad + kx, ci]
//
// (taps outside the image read zero). It is the weight gradient of a Linear layer whose input
// is the im2col matrix, never built: each invocation owns one tap, four input channels and TN
// output channels, and walks the pixels. x is [batch, in_h, in_w, in_c4 * 4] (the stem's three
// colours padded to four); only channels below in_c are written. llvmpipe ends a loop statement
// after 65535 iterations in all, so the pixels are walked in dispatches of at most 32768, each
// adding to the last (FLAG_ACCUMULATE).

struct Params {
    in_h: u32,
    in_w: u32,
    in_c4: u32,
    in_c: u32,
    out_h: u32,
    out_w: u32,
    out_c: u32,
    k: u32,
    stride: u32,
    pad: u32,
    q_start: u32,
    q_len: u32,
    offset: u32,
    flags: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG_X: u32 = 16u; // spec
const WG_Y: u32 = 4u; // spec
const TN: u32 = 4u; // spec

const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> dw: array<f32>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x; // tap * in_c4 + ci4
    let first_co = gid.y * TN;
    if ((col >= p.k * p.k * p.in_c4) | (first_co >= p.out_c)) {
        return;
    }
    let ci4 = col % p.in_c4;
    let tap = col / p.in_c4;
    let ky = tap / p.k;
    let kx = tap % p.k;
    // unroll i < TN
    // Output channels past out_c read the last one again and store nothing.
    let co{i} = min(first_co + {i}u, p.out_c - 1u);
    var acc{i} = vec4<f32>(0.0);
    // end unroll
    let plane = p.out_h * p.out_w;
    for (var q = p.q_start; q < p.q_start + p.q_len; q++) {
        let r = q % plane;
        let iy = i32((r / p.out_w) * p.stride + ky) - i32(p.pad);
        let ix = i32((r % p.out_w) * p.stride + kx) - i32(p.pad);
        let inside = (iy >= 0) & (iy < i32(p.in_h)) & (ix >= 0) & (ix < i32(p.in_w));
        let at = select(0u, (((q / plane) * p.in_h + u32(iy)) * p.in_w + u32(ix)) * p.in_c4 + ci4, inside);
        let xv = select(vec4<f32>(0.0), x[at], inside);
        let g_row = q * p.out_c;
        // unroll i < TN
        acc{i} += dy[g_row + co{i}] * xv;
        // end unroll
    }
    let accumulate = flag(FLAG_ACCUMULATE);
    let tap_size = p.k * p.k;
    // unroll i < TN
    if (first_co + {i}u < p.out_c) {
        for (var j = 0u; j < 4u; j++) {
            let ci = ci4 * 4u + j;
            if (ci < p.in_c) {
                let at = p.offset + (co{i} * p.in_c + ci) * tap_size + tap;
                if (accumulate) {
                    dw[at] = dw[at] + acc{i}[j];
                } else {
                    dw[at] = acc{i}[j];
                }
            }
        }
    }
    // end unroll
}
