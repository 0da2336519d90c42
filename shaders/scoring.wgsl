// DriveSuprim's combined score from the nine head logits of one batch row, laid out head-major:
// logits[b, h, n] for h in (NC, DAC, TTC, EP, DDC, LK, TL, HC, IMI).
//
//   score = w_imi * log(softmax_n(imi)) + w_tl * log(sig(TL)) + w_nc * log(sig(NC))
//         + w_dac * log(sig(DAC)) + w_ddc * log(sig(DDC))
//         + w_group * log(c_ttc * sig(TTC) + c_ep * sig(EP) + c_lk * sig(LK) + c_hc * sig(HC))
//
// By default the logarithms are taken the way the official PyTorch code does, in two fp32 steps
// (probability first, then log), so a probability that underflows to 0 gives -inf and vetoes the
// candidate exactly as there. FLAG_STABLE selects the numerically stable forms instead
// (log-softmax via the log-sum-exp, log-sigmoid as -softplus(-x)).
//
// A grid of (parts, batch rows) workgroups. Each workgroup reduces the whole row's imitation
// logits (max, then the sum of exp: 2n cheap reads, in the same order in every workgroup, so
// the result is identical across parts) and then scores only its part of the candidates, the
// expensive pass, so a single frame spreads over `parts` workgroups. With SUBGROUPS (GPUs
// with SUBGROUP) the two reductions go through subgroupMax / subgroupAdd and one barrier each.

struct Params {
    n: u32,
    in_batch: u32,    // floats between batch rows of `logits`
    out_batch: u32,   // floats between batch rows of `score`
    flags: u32,   // FLAG_STABLE: log-sum-exp forms
    neg_inf_bits: u32, // 0xff800000: WGSL has no infinite literal
    part_len: u32,     // candidates scored per workgroup
    _pad0: u32,
    _pad1: u32,
    w_imi: f32,
    w_tl: f32,
    w_nc: f32,
    w_dac: f32,
    w_ddc: f32,
    w_group: f32,
    c_ttc: f32,
    c_ep: f32,
    c_lk: f32,
    c_hc: f32,
    _pad3: f32,
    _pad4: f32,
}

const WG: u32 = 256u;
const SUBGROUPS: bool = false; // spec
const NC: u32 = 0u;
const DAC: u32 = 1u;
const TTC: u32 = 2u;
const EP: u32 = 3u;
const DDC: u32 = 4u;
const LK: u32 = 5u;
const TL: u32 = 6u;
const HC: u32 = 7u;
const IMI: u32 = 8u;

const FLAG_STABLE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read_write> score: array<f32>;

var<workgroup> red: array<f32, WG>;

fn logit(b: u32, head: u32, i: u32) -> f32 {
    return logits[b * p.in_batch + head * p.n + i];
}

fn log_or_neg_inf(x: f32) -> f32 {
    return select(log(x), bitcast<f32>(p.neg_inf_bits), x <= 0.0);
}

fn log_sigmoid(x: f32) -> f32 {
    if (flag(FLAG_STABLE)) {
        return min(x, 0.0) - log(1.0 + exp(-abs(x)));
    }
    return log_or_neg_inf(1.0 / (1.0 + exp(-x)));
}

// log(c_ttc*sig(TTC) + c_ep*sig(EP) + c_lk*sig(LK) + c_hc*sig(HC)). The stable form adds the
// terms in log space (log c + log sig x, then log-sum-exp), so it stays finite when every
// sigmoid underflows.
fn log_group(b: u32, i: u32) -> f32 {
    let x = vec4<f32>(logit(b, TTC, i), logit(b, EP, i), logit(b, LK, i), logit(b, HC, i));
    let c = vec4<f32>(p.c_ttc, p.c_ep, p.c_lk, p.c_hc);
    if (!flag(FLAG_STABLE)) {
        let s = 1.0 / (1.0 + exp(-x));
        return log_or_neg_inf(dot(c, s));
    }
    let ls = min(x, vec4<f32>(0.0)) - log(1.0 + exp(-abs(x)));
    let used = c > vec4<f32>(0.0);
    let t = select(vec4<f32>(-3.402823e38), log(max(c, vec4<f32>(1e-30))) + ls, used);
    let m = max(max(t.x, t.y), max(t.z, t.w));
    let e = select(vec4<f32>(0.0), exp(t - m), used);
    return m + log((e.x + e.y) + (e.z + e.w));
}

// if SUBGROUPS
var<private> subgroup_lane: u32;

// The max / sum over the workgroup of every lane's `v`, seen by all lanes: per subgroup, then
// over the subgroups' results in slot order (each subgroup's first lane holds its result; the
// subgroups' layout does not matter).
fn workgroup_max(v: f32, lid: u32) -> f32 {
    let part = subgroupMax(v);
    red[lid] = select(-3.402823e38, part, subgroup_lane == 0u);
    workgroupBarrier();
    var m = -3.402823e38;
    for (var i = 0u; i < WG; i++) {
        m = max(m, red[i]);
    }
    workgroupBarrier();
    return m;
}

fn workgroup_sum(v: f32, lid: u32) -> f32 {
    let part = subgroupAdd(v);
    red[lid] = select(0.0, part, subgroup_lane == 0u);
    workgroupBarrier();
    var total = 0.0;
    for (var i = 0u; i < WG; i++) {
        total += red[i];
    }
    workgroupBarrier();
    return total;
}
// end if

// if !SUBGROUPS
// The max / sum over the workgroup of every lane's `v`, seen by all lanes: pairwise in
// workgroup memory, a fixed order.
fn workgroup_max(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] = max(red[lid], red[lid + s]);
        }
        workgroupBarrier();
    }
    let m = red[0];
    workgroupBarrier();
    return m;
}

fn workgroup_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] = red[lid] + red[lid + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}
// end if

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    // if SUBGROUPS
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    // if SUBGROUPS
    subgroup_lane = lane;
    // end if
    let b = wid.y;
    var mx = -3.402823e38;
    for (var i = lid; i < p.n; i += WG) {
        mx = max(mx, logit(b, IMI, i));
    }
    let gmax = workgroup_max(mx, lid);
    var sum = 0.0;
    for (var i = lid; i < p.n; i += WG) {
        sum += exp(logit(b, IMI, i) - gmax);
    }
    let total = workgroup_sum(sum, lid);
    let inv_total = 1.0 / total;
    let log_total = log(total);
    let stable = flag(FLAG_STABLE);
    let part_end = min((wid.x + 1u) * p.part_len, p.n);
    for (var i = wid.x * p.part_len + lid; i < part_end; i += WG) {
        let z = logit(b, IMI, i) - gmax;
        var imi: f32;
        if (stable) {
            imi = z - log_total;
        } else {
            imi = log_or_neg_inf(exp(z) * inv_total);
        }
        score[b * p.out_batch + i] = p.w_imi * imi
            + p.w_tl * log_sigmoid(logit(b, TL, i))
            + p.w_nc * log_sigmoid(logit(b, NC, i))
            + p.w_dac * log_sigmoid(logit(b, DAC, i))
            + p.w_ddc * log_sigmoid(logit(b, DDC, i))
            + p.w_group * log_group(b, i);
    }
}
