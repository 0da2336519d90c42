// Training-mode BatchNorm's elementwise passes over a channels-last view, with the batch
// statistics in `stats` (mean at 0, invstd at `channels`, and for the backward sum(dy) and
// dgamma at 2 and 3 times `channels`, batch_norm_finalize.wgsl) and gamma, beta at float
// offsets of a parameter page:
//   forward (mode 0):  y = (x - mean) * invstd * gamma + beta, + residual with FLAG_RESIDUAL,
//                      then ReLU with FLAG_RELU (ResNet's bn2 + shortcut + relu in one pass)
//   backward (mode 1): dx = gamma * invstd * (dy - sum(dy) / n - xhat * dgamma / n), xhat =
//                      (x - mean) * invstd: the gradient through the batch statistics too.
// `other` is the residual (forward) or dy (backward); `out` is y or dx.

struct Params {
    len4: u32,
    c4: u32,
    rows: u32,
    mode: u32,
    gamma_offset: u32,
    beta_offset: u32,
    flags: u32,
    _pad0: u32,
}

const WG: u32 = 64u; // spec

const FLAG_RESIDUAL: u32 = host;
const FLAG_RELU: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> other: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> stats: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> params: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<vec4<f32>>;

fn param4(offset: u32, c: u32) -> vec4<f32> {
    let at = offset + c * 4u;
    return vec4<f32>(params[at], params[at + 1u], params[at + 2u], params[at + 3u]);
}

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
    let c = i % p.c4;
    let mean = stats[c];
    let invstd = stats[p.c4 + c];
    let gamma = param4(p.gamma_offset, c);
    let xhat = (x[i] - mean) * invstd;
    if (p.mode == 0u) {
        var y = xhat * gamma + param4(p.beta_offset, c);
        if (flag(FLAG_RESIDUAL)) {
            y += other[i];
        }
        if (flag(FLAG_RELU)) {
            y = max(y, vec4<f32>(0.0));
        }
        out[i] = y;
    } else {
        let n = f32(p.rows);
        let sum_dy = stats[2u * p.c4 + c];
        let dgamma = stats[3u * p.c4 + c];
        out[i] = gamma * invstd * (other[i] - sum_dy / n - xhat * dgamma / n);
    }
}
