// Copies, repeats and row broadcasts into a packed tensor, in vec4s:
//
//   out[i] = src[src_offset + (i / outer) * outer_stride + i % inner]       for i < len
//
// A parameter copied out of its page (outer = inner = len, outer_stride 0), the vocabulary
// encoder's output repeated for every batch item (inner = one item, outer_stride 0), the
// keyval embedding repeated likewise, the ego status repeated over every candidate of its
// batch item (outer = candidates * 8 floats, outer_stride = 8, inner = 8). All counts are in
// vec4s.

struct Params {
    len: u32,
    outer: u32,
    outer_stride: u32,
    inner: u32,
    src_offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.len) {
        return;
    }
    out[i] = src[p.src_offset + (i / p.outer) * p.outer_stride + i % p.inner];
}
