// The imitation loss, one row (a sample's candidates) per workgroup: cross-entropy of the
// student's logits z against the probabilities p = softmax(l) of the target logits l (-dist^2 /
// sigma, shifted by the host so that their largest is 0), as F.cross_entropy with probability
// targets computes it, with its gradient:
//   loss_row = -sum_j p_j log_softmax(z)_j,    grad_j = (softmax(z)_j * sum_j p_j - p_j) * scale
// scale = weight / rows (the mean over the batch). With FLAG_INDEXED, candidate j of a row takes
// its target logit from l[row, indices[row, j]]: the refinement's candidates, a subset of the
// vocabulary, over which the target softmax is taken anew. Each row writes scale times its
// loss to partials[partial_offset + row]. Row r's logits start at logits_offset + r *
// logits_stride (one head's row of [batch, heads, n] logits); the gradient is packed, added
// to what is there with FLAG_ACCUMULATE.

struct Params {
    n: u32,
    flags: u32,
    partial_offset: u32,
    target_n: u32,
    scale: f32,
    logits_offset: u32,
    logits_stride: u32,
    _pad0: u32,
}

const WG: u32 = 256u;
const FLAG_INDEXED: u32 = host;
const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read> target_logits: array<f32>;
@group(0) @binding(3) var<storage, read> indices: array<u32>;
@group(0) @binding(4) var<storage, read_write> grad: array<f32>;
@group(0) @binding(5) var<storage, read_write> partials: array<f32>;

var<workgroup> red: array<f32, WG>;

fn target_logit(row: u32, j: u32) -> f32 {
    if (flag(FLAG_INDEXED)) {
        return target_logits[row * p.target_n + indices[row * p.n + j]];
    }
    return target_logits[row * p.target_n + j];
}

// The workgroup's max (is_max) or sum of `v`; every invocation gets the result.
fn reduce(lid: u32, v: f32, is_max: bool) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            let other = red[lid + half];
            red[lid] = select(red[lid] + other, max(red[lid], other), is_max);
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let row = wid.x + wid.y * nwg.x;
    let base = row * p.n;
    let zbase = p.logits_offset + row * p.logits_stride;
    var zmax = -3.4028235e38;
    var lmax = -3.4028235e38;
    for (var j = lid; j < p.n; j = j + WG) {
        zmax = max(zmax, logits[zbase + j]);
        lmax = max(lmax, target_logit(row, j));
    }
    zmax = reduce(lid, zmax, true);
    lmax = reduce(lid, lmax, true);
    var zsum = 0.0;
    var lsum = 0.0;
    for (var j = lid; j < p.n; j = j + WG) {
        zsum = zsum + exp(logits[zbase + j] - zmax);
        lsum = lsum + exp(target_logit(row, j) - lmax);
    }
    zsum = reduce(lid, zsum, false);
    lsum = reduce(lid, lsum, false);
    let log_zsum = log(zsum);
    var psum = 0.0;
    var loss = 0.0;
    for (var j = lid; j < p.n; j = j + WG) {
        let pj = exp(target_logit(row, j) - lmax) / lsum;
        psum = psum + pj;
        loss = loss - pj * (logits[zbase + j] - zmax - log_zsum);
    }
    psum = reduce(lid, psum, false);
    loss = reduce(lid, loss, false);
    for (var j = lid; j < p.n; j = j + WG) {
        let pj = exp(target_logit(row, j) - lmax) / lsum;
        let sj = exp(logits[zbase + j] - zmax) / zsum;
        let g = (sj * psum - pj) * p.scale;
        if (flag(FLAG_ACCUMULATE)) {
            grad[base + j] = grad[base + j] + g;
        } else {
            grad[base + j] = g;
        }
    }
    if (lid == 0u) {
        partials[p.partial_offset + row] = loss * p.scale;
    }
}
