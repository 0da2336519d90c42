// A ViT's token rows: the class token, then the patch embeddings, each plus its positional row.
//
//   out[b, 0, :] = cls + pos[0],   out[b, r, :] = patches[b, r - 1, :] + pos[r]   (r = 1..rows-1)
//
// One invocation per vec4 of the output.

struct Params {
    rows: u32,   // patches + 1
    c4: u32,
    batch: u32,
    _pad: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> patches: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> cls: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> pos: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> dst: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.batch * p.rows * p.c4) {
        return;
    }
    let c = i % p.c4;
    let r = (i / p.c4) % p.rows;
    let b = i / (p.c4 * p.rows);
    var x: vec4<f32>;
    if (r == 0u) {
        x = cls[c];
    } else {
        x = patches[(b * (p.rows - 1u) + r - 1u) * p.c4 + c];
    }
    dst[i] = x + pos[r * p.c4 + c];
}
