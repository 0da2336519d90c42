// A convolution weight gradient computed as a GEMM, [out_c, taps, in_c4 * 4], added into (or
// written to) its gradient page in PyTorch's [out_c, in_c, k, k] order at float `offset`; the
// padding channels at and above in_c are dropped.

struct Params {
    out_c: u32,
    in_c: u32,
    in_c4: u32,
    taps: u32,
    offset: u32,
    replace: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> product: array<f32>;
@group(0) @binding(2) var<storage, read_write> dw: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // i runs over PyTorch's order: (co, ci, tap).
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.out_c * p.in_c * p.taps) {
        return;
    }
    let tap = i % p.taps;
    let ci = (i / p.taps) % p.in_c;
    let co = i / (p.taps * p.in_c);
    let v = product[(co * p.taps + tap) * p.in_c4 * 4u + ci];
    if (p.replace != 0u) {
        dw[p.offset + i] = v;
    } else {
        dw[p.offset + i] = dw[p.offset + i] + v;
    }
}
