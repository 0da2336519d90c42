// One metric head's binary cross-entropy with logits, mean-reduced and weighted, as
// F.binary_cross_entropy_with_logits computes it, with its gradient:
//   loss_i = (1 - y_i) x_i - log_sigmoid(x_i),      d loss_i / d x_i = sigmoid(x_i) - y_i
//   grad[i] = (sigmoid(x_i) - y_i) * scale,         scale = weight / count (the mean and the weight)
// Each workgroup also writes scale times its elements' summed loss to partials[partial_offset +
// workgroup], for reduce_sum to add up in a fixed order.
// The target is built here: with FLAG_TEACHER the soft label y + clamp(sigmoid(t) - y, -shift,
// shift) toward the teacher's logit t (the official self-distillation), then with
// FLAG_THREE_TO_TWO a target of exactly 0.5 becomes 0 (the official `three_to_two_classes`,
// for the collision and driving-direction heads). Logit i (and the teacher's) is at
// logits_offset + (i / row_len) * row_stride + i % row_len: one head's rows of [batch, heads, n]
// logits; targets (from targets_offset) and gradient are packed. FLAG_ACCUMULATE adds the
// gradient to what is there (the soft loss's, on top of the hard one's).

struct Params {
    count: u32,
    flags: u32,
    partial_offset: u32,
    logits_offset: u32,
    scale: f32,
    shift: f32,
    row_len: u32,
    row_stride: u32,
    targets_offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 256u;
const FLAG_TEACHER: u32 = host;
const FLAG_THREE_TO_TWO: u32 = host;
const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read> targets: array<f32>;
@group(0) @binding(3) var<storage, read> teacher: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad: array<f32>;
@group(0) @binding(5) var<storage, read_write> partials: array<f32>;

var<workgroup> sums: array<f32, WG>;

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

fn log_sigmoid(x: f32) -> f32 {
    return min(x, 0.0) - log(1.0 + exp(-abs(x)));
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let group = wid.x + wid.y * nwg.x;
    let i = group * WG + lid;
    var loss = 0.0;
    if (i < p.count) {
        let at = p.logits_offset + (i / p.row_len) * p.row_stride + i % p.row_len;
        let x = logits[at];
        var y = targets[p.targets_offset + i];
        if (flag(FLAG_TEACHER)) {
            y = y + clamp(sigmoid(teacher[at]) - y, -p.shift, p.shift);
        }
        if (flag(FLAG_THREE_TO_TWO) && y == 0.5) {
            y = 0.0;
        }
        loss = (1.0 - y) * x - log_sigmoid(x);
        let g = (sigmoid(x) - y) * p.scale;
        if (flag(FLAG_ACCUMULATE)) {
            grad[i] = grad[i] + g;
        } else {
            grad[i] = g;
        }
    }
    sums[lid] = loss;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            sums[lid] = sums[lid] + sums[lid + half];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        partials[p.partial_offset + group] = sums[0] * p.scale;
    }
}
