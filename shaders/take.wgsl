// Per-candidate values picked by index, for `heads` rows of values at once: the refinement's
// labels, the vocabulary's labels of each batch item's top-k candidates,
//
//   out[(h * batch + b) * k + i] = src[(h * batch + b) * n + indices[b * k + i]]
//
// (indices past n read 0).

struct Params {
    n: u32,
    k: u32,
    batch: u32,
    heads: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> indices: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let o = (wid.x + wid.y * nwg.x) * WG + lid;
    if (o >= p.heads * p.batch * p.k) {
        return;
    }
    let i = o % p.k;
    let row = o / p.k; // h * batch + b
    let b = row % p.batch;
    let j = indices[b * p.k + i];
    var v = 0.0;
    if (j < p.n) {
        v = src[row * p.n + j];
    }
    out[o] = v;
}
