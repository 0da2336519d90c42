// Convolution as an implicit GEMM over channels-last (NHWC) tensors whose channel count is a
// multiple of 4, so every load is a vec4 along input channels.
//
//   out[b, y, x, co] = bias[co] + sum_{ky, kx, ci} in[b, y*s - pad + ky, x*s - pad + kx, ci]
//                                                  * w[co, ky, kx, ci]
//                      (+ residual[b, y, x, co]) (ReLU)
//
// BatchNorm is folded into w and bias at load time. Taps outside the image read as zero. Each
// invocation owns TM output pixels (along the flattened b*y*x axis) by TN output channels.

struct Params {
    in_h: u32,
    in_w: u32,
    in_c4: u32,
    out_h: u32,
    out_w: u32,
    out_c: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    batch: u32,
    flags: u32,   // bit 0: add residual, bit 1: ReLU
}

const TM: u32 = 8u; // spec
const TN: u32 = 4u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 4u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let plane = p.out_h * p.out_w;
    let npix = p.batch * plane;
    let pix0 = gid.y * TM;
    let co0 = gid.x * TN;
    if (pix0 >= npix || co0 >= p.out_c) {
        return;
    }
    var iy0: array<i32, TM>;
    var ix0: array<i32, TM>;
    var img: array<u32, TM>;
    for (var i = 0u; i < TM; i++) {
        let pix = min(pix0 + i, npix - 1u);
        let b = pix / plane;
        let r = pix % plane;
        iy0[i] = i32((r / p.out_w) * p.stride) - i32(p.pad);
        ix0[i] = i32((r % p.out_w) * p.stride) - i32(p.pad);
        img[i] = b * p.in_h * p.in_w;
    }
    let taps = p.kh * p.kw * p.in_c4;
    var w_row: array<u32, TN>;
    for (var j = 0u; j < TN; j++) {
        w_row[j] = min(co0 + j, p.out_c - 1u) * taps;
    }
    var acc: array<vec4<f32>, TM * TN>;
    for (var ky = 0u; ky < p.kh; ky++) {
        for (var kx = 0u; kx < p.kw; kx++) {
            var base: array<u32, TM>;
            var inside: array<bool, TM>;
            for (var i = 0u; i < TM; i++) {
                let iy = iy0[i] + i32(ky);
                let ix = ix0[i] + i32(kx);
                inside[i] = iy >= 0 && iy < i32(p.in_h) && ix >= 0 && ix < i32(p.in_w);
                base[i] = select(0u, (img[i] + u32(iy) * p.in_w + u32(ix)) * p.in_c4, inside[i]);
            }
            let tap = (ky * p.kw + kx) * p.in_c4;
            for (var ci = 0u; ci < p.in_c4; ci++) {
                var w: array<vec4<f32>, TN>;
                for (var j = 0u; j < TN; j++) {
                    w[j] = weight[w_row[j] + tap + ci];
                }
                for (var i = 0u; i < TM; i++) {
                    let x = select(vec4<f32>(0.0), src[base[i] + ci], inside[i]);
                    for (var j = 0u; j < TN; j++) {
                        acc[i * TN + j] += x * w[j];
                    }
                }
            }
        }
    }
    for (var i = 0u; i < TM; i++) {
        let pix = pix0 + i;
        if (pix >= npix) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let co = co0 + j;
            if (co < p.out_c) {
                let s = acc[i * TN + j];
                var v = (s.x + s.y) + (s.z + s.w) + bias[co];
                let at = pix * p.out_c + co;
                if ((p.flags & 1u) != 0u) {
                    v = v + residual[at];
                }
                if ((p.flags & 2u) != 0u) {
                    v = max(v, 0.0);
                }
                dst[at] = v;
            }
        }
    }
}
