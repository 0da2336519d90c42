// The half of the convolutions that conv2d.wgsl and conv2d_staged.wgsl share (each kernel's
// source is its own file followed by this one): the uniform, the weight mirror, the epilogue's
// bindings and the epilogue (bias, residual, ReLU, the store).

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
    flags: u32,   // FLAG_RESIDUAL, FLAG_RELU
}

const FLAG_RESIDUAL: u32 = host;
const FLAG_RELU: u32 = host;

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
// mirror 2 weight texel_w
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> dst: array<f32>;

// Four output channels of one pixel, finished as one vector (one epilogue per tile element keeps
// the unrolled shader small for SwiftShader's compiler), stored channel by channel below out_c.
fn put4(v: vec4<f32>, b: vec4<f32>, pix: u32, npix: u32, co4: u32) {
    let co = co4 * 4u;
    if ((pix >= npix) | (co >= p.out_c)) {
        return;
    }
    let at = pix * p.out_c + co;
    var r = v + b;
    if (flag(FLAG_RESIDUAL)) {
        let last = p.out_c - 1u - co;
        r = r + vec4<f32>(residual[at], residual[at + min(1u, last)], residual[at + min(2u, last)],
                          residual[at + min(3u, last)]);
    }
    if (flag(FLAG_RELU)) {
        r = max(r, vec4<f32>(0.0));
    }
    dst[at] = r.x;
    if (co + 1u < p.out_c) {
        dst[at + 1u] = r.y;
    }
    if (co + 2u < p.out_c) {
        dst[at + 2u] = r.z;
    }
    if (co + 3u < p.out_c) {
        dst[at + 3u] = r.w;
    }
}

// The bias of four output channels, loaded once for all TM pixels (each storage load is a
// per-lane loop on lavapipe); channels past out_c repeat the last one and are never stored.
fn bias4(co4: u32) -> vec4<f32> {
    let co = co4 * 4u;
    let last = p.out_c - 1u;
    return vec4<f32>(bias[min(co, last)], bias[min(co + 1u, last)], bias[min(co + 2u, last)],
                     bias[min(co + 3u, last)]);
}

