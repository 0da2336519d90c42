// Finishes a training-mode BatchNorm reduction (batch_norm_partials.wgsl) for one channel per
// invocation, summing the blocks in order (the same order every run: deterministic). By
// `mode`:
//   0: stats.mean = sum(x) / rows
//   1: var = sum((x - mean)^2) / rows (biased, what normalises); stats.invstd =
//      1 / sqrt(var + eps); with FLAG_RUNNING the running statistics move by `momentum`,
//      the variance unbiased (rows / (rows - 1)), as PyTorch's BatchNorm does in training
//   2: dbeta = sum(dy), dgamma = sum(dy * (x - mean)) * invstd, into float offsets of a
//      gradient buffer (FLAG_ACCUMULATE adds, as autograd sums over the student's views), and
//      both into stats (at 2 and 3 times `channels`) for the input gradient's pass.
//   3: evaluation mode (the EMA teacher): stats from the running statistics, no partials.
// `out` is the running statistics' buffer in modes 1 and 3, the gradients' in mode 2.

struct Params {
    channels: u32,
    blocks: u32,
    rows: u32,
    mode: u32,
    eps: f32,
    momentum: f32,
    offset_a: u32, // running mean or dgamma
    offset_b: u32, // running var or dbeta
    flags: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u; // spec

const FLAG_RUNNING: u32 = host;
const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> partials: array<f32>;
@group(0) @binding(2) var<storage, read_write> stats: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.channels) {
        return;
    }
    if (p.mode == 3u) {
        stats[c] = out[p.offset_a + c];
        stats[p.channels + c] = 1.0 / sqrt(out[p.offset_b + c] + p.eps);
        return;
    }
    var a = 0.0;
    var b = 0.0;
    for (var blk = 0u; blk < p.blocks; blk++) {
        a += partials[(blk * 2u) * p.channels + c];
        b += partials[(blk * 2u + 1u) * p.channels + c];
    }
    let n = f32(p.rows);
    if (p.mode == 0u) {
        stats[c] = a / n;
    } else if (p.mode == 1u) {
        let var_biased = a / n;
        stats[p.channels + c] = 1.0 / sqrt(var_biased + p.eps);
        if (flag(FLAG_RUNNING)) {
            let unbiased = a / max(n - 1.0, 1.0);
            let ma = p.offset_a + c;
            let mb = p.offset_b + c;
            out[ma] = (1.0 - p.momentum) * out[ma] + p.momentum * stats[c];
            out[mb] = (1.0 - p.momentum) * out[mb] + p.momentum * unbiased;
        }
    } else {
        let dgamma = b * stats[p.channels + c];
        stats[2u * p.channels + c] = a;
        stats[3u * p.channels + c] = dgamma;
        let ga = p.offset_a + c;
        let gb = p.offset_b + c;
        if (flag(FLAG_ACCUMULATE)) {
            out[ga] = out[ga] + dgamma;
            out[gb] = out[gb] + a;
        } else {
            out[ga] = dgamma;
            out[gb] = a;
        }
    }
}
