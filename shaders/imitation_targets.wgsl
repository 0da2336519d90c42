// The imitation loss's target logits: for batch item b and vocabulary entry j,
//
//   l[b, j] = -sum over the 8 sampled poses t (poses 4, 9, ..., 39) and x, y, heading c of
//             (vocab[j, t, c] - g[b, t, c])^2 / sigma
//
// with g the item's 8 ground-truth poses [batch, 8, 3]. With FLAG_TEACHER the ground truth is
// first moved toward the teacher's plan, the vocabulary entry teacher[b], by at most `shift`
// per coordinate (the official soft label, heading included). The official code computes this
// in float64 from float64 targets; here the differences are taken in f32 before squaring,
// which keeps the logits that matter to the softmax (the small ones) to a few ulps.

struct Params {
    n: u32,
    batch: u32,
    poses: u32,
    flags: u32,
    inv_sigma: f32,
    shift: f32,
    vocab_offset: u32,
    _pad0: u32,
}

const WG: u32 = 64u; // spec
const FLAG_TEACHER: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> vocab: array<f32>;
@group(0) @binding(2) var<storage, read> gt: array<f32>;
@group(0) @binding(3) var<storage, read> teacher: array<u32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

fn sampled(j: u32, t: u32, c: u32) -> f32 {
    return vocab[p.vocab_offset + (j * p.poses + 5u * t + 4u) * 3u + c];
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let o = (wid.x + wid.y * nwg.x) * WG + lid;
    if (o >= p.n * p.batch) {
        return;
    }
    let b = o / p.n;
    let j = o % p.n;
    let use_teacher = flag(FLAG_TEACHER);
    var sum = 0.0;
    for (var t = 0u; t < 8u; t++) {
        for (var c = 0u; c < 3u; c++) {
            var g = gt[(b * 8u + t) * 3u + c];
            if (use_teacher) {
                g = g + clamp(sampled(teacher[b], t, c) - g, -p.shift, p.shift);
            }
            let diff = sampled(j, t, c) - g;
            sum = sum + diff * diff;
        }
    }
    out[o] = -sum * p.inv_sigma;
}
