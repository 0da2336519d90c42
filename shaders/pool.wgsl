// Pooling over channels-last tensors, one invocation per (output pixel, group of 4 channels).
//
//   max_pool:     k x k window, stride s, padding p; padded taps, and in ceil mode the taps of a
//                 last window hanging over the edge, are ignored (PyTorch's -inf pad).
//   adaptive_avg: PyTorch AdaptiveAvgPool2d bins: rows [floor(i*H/oh), ceil((i+1)*H/oh)).
//
// Input image b starts at vec4 in_offset4 + b * in_image4 (a pixel set inside longer rows);
// the output is packed.

struct Params {
    in_h: u32,
    in_w: u32,
    c4: u32,
    out_h: u32,
    out_w: u32,
    batch: u32,
    kernel: u32,
    stride: u32,
    pad: u32,
    in_offset4: u32,
    in_image4: u32,
    _pad: u32,
}

const WG: u32 = 64u; // spec

const STORAGE: bool = false; // spec

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

// With STORAGE (GPUs) the activations are read from their storage buffers instead of
// texture mirrors, so nothing is copied into a texture before this kernel runs.
// if !STORAGE
// mirror 1 src_tex src
// else
@group(0) @binding(1) var<storage, read> src_buf: array<vec4<f32>>;

fn src(i: u32) -> vec4<f32> {
    return src_buf[i];
}
// end if

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}

@compute @workgroup_size(WG, 1, 1)
fn max_pool(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let id = linear_id(wid, nwg, lid);
    let total = p.batch * p.out_h * p.out_w * p.c4;
    if (id >= total) {
        return;
    }
    let c = id % p.c4;
    let pix = id / p.c4;
    let ox = pix % p.out_w;
    let oy = (pix / p.out_w) % p.out_h;
    let b = pix / (p.out_w * p.out_h);
    let image = p.in_offset4 + b * p.in_image4;
    let y0 = i32(oy * p.stride) - i32(p.pad);
    let x0 = i32(ox * p.stride) - i32(p.pad);
    var best = vec4<f32>(-3.402823e38);
    for (var ky = 0u; ky < p.kernel; ky++) {
        let y = y0 + i32(ky);
        if (y < 0 || y >= i32(p.in_h)) {
            continue;
        }
        for (var kx = 0u; kx < p.kernel; kx++) {
            let x = x0 + i32(kx);
            if (x < 0 || x >= i32(p.in_w)) {
                continue;
            }
            best = max(best, src(image + (u32(y) * p.in_w + u32(x)) * p.c4 + c));
        }
    }
    dst[id] = best;
}

@compute @workgroup_size(WG, 1, 1)
fn adaptive_avg(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let id = linear_id(wid, nwg, lid);
    let total = p.batch * p.out_h * p.out_w * p.c4;
    if (id >= total) {
        return;
    }
    let c = id % p.c4;
    let pix = id / p.c4;
    let ox = pix % p.out_w;
    let oy = (pix / p.out_w) % p.out_h;
    let b = pix / (p.out_w * p.out_h);
    let image = p.in_offset4 + b * p.in_image4;
    let y_lo = (oy * p.in_h) / p.out_h;
    let y_hi = ((oy + 1u) * p.in_h + p.out_h - 1u) / p.out_h;
    let x_lo = (ox * p.in_w) / p.out_w;
    let x_hi = ((ox + 1u) * p.in_w + p.out_w - 1u) / p.out_w;
    var sum = vec4<f32>(0.0);
    for (var y = y_lo; y < y_hi; y++) {
        for (var x = x_lo; x < x_hi; x++) {
            sum += src(image + (y * p.in_w + x) * p.c4 + c);
        }
    }
    dst[id] = sum / f32((y_hi - y_lo) * (x_hi - x_lo));
}
