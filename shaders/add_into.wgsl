// dst[offset + i] += src[i] over `len4` vec4s (dst[offset + i] = src[i] with `replace`): a
// product computed apart added to a gradient page, as autograd sums a parameter's gradient
// over its uses (a GEMM cannot read and write one buffer).

struct Params {
    len4: u32,
    offset4: u32,
    replace: u32,
    _pad0: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.len4) {
        return;
    }
    if (p.replace != 0u) {
        dst[p.offset4 + i] = src[i];
    } else {
        dst[p.offset4 + i] = dst[p.offset4 + i] + src[i];
    }
}
