// VoVNet's effective squeeze-excitation (eSE), around a 1x1 conv that runs as a GEMM between
// the two steps:
//
//   channel_mean: mean[b, c] = sum_p y[b, p, c] / pixels      (the global average pool)
//   excite:       out[b, p, c] = y[b, p, c] * relu6(s[b, c] + 3) / 6  (+ residual[b, p, c])
//
// Channels-last, c a multiple of 4, everything as vec4 of channels. The mean is one workgroup
// per (image, 4 channels): each lane sums a strided share of the pixels, then the lanes' sums
// are added pairwise in workgroup memory (a fixed order, so the result is deterministic).
//
// The feature maps are read through their texture mirrors (llvmpipe loads a storage buffer one
// lane and one component at a time; the OSA block's input mirror is current already, for its
// first projection), or with STORAGE (GPUs) from their storage buffers.

struct Params {
    pixels: u32,
    c4: u32,
    batch: u32,
    flags: u32,   // FLAG_RESIDUAL (excite)
}

const WG: u32 = 64u; // spec
const STORAGE: bool = false; // spec

const FLAG_RESIDUAL: u32 = host;
const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
// if STORAGE
@group(0) @binding(1) var<storage, read> y: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> residual: array<vec4<f32>>;

fn y_at(i: u32) -> vec4<f32> {
    return y[i];
}

fn residual_at(i: u32) -> vec4<f32> {
    return residual[i];
}
// else
// mirror 1 y_tex y_at
// mirror 3 residual_tex residual_at
// end if
@group(0) @binding(2) var<storage, read> s: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> dst: array<vec4<f32>>;

var<workgroup> partial: array<vec4<f32>, WG>;

// dst[b * c4 + c] = mean over the pixels of image b; workgroup (c, b).
@compute @workgroup_size(WG, 1, 1)
fn channel_mean(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x;
    let b = wid.y;
    let image = b * p.pixels * p.c4;
    var sum = vec4<f32>(0.0);
    for (var px = lid; px < p.pixels; px += WG) {
        sum += y_at(image + px * p.c4 + c);
    }
    partial[lid] = sum;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            partial[lid] = partial[lid] + partial[lid + half];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        dst[b * p.c4 + c] = partial[0] / f32(p.pixels);
    }
}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}

// One invocation per vec4 of the output.
@compute @workgroup_size(WG, 1, 1)
fn excite(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.batch * p.pixels * p.c4) {
        return;
    }
    let c = i % p.c4;
    let b = i / (p.pixels * p.c4);
    // PyTorch's Hsigmoid: F.relu6(x + 3.0) / 6.0, a division as there.
    let gate = clamp(s[b * p.c4 + c] + 3.0, vec4<f32>(0.0), vec4<f32>(6.0)) / 6.0;
    var r = y_at(i) * gate;
    if (flag(FLAG_RESIDUAL)) {
        r = r + residual_at(i);
    }
    dst[i] = r;
}
