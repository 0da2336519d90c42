// Post-norm residual LayerNorm over rows of C = 4*c4 channels:
//   out[r] = (z - mean(z)) / sqrt(var(z) + eps) * gamma + beta[r / beta_period],
//   z = x[r % x_period] (+ y[r])
// `x_period` lets one x (an input-independent query set) serve every batch item; a beta row per
// batch item is how the planner adds the ego-status encoding for free.
// One invocation per row; the row is read three times (mean, variance, output), which stays in
// cache for C = 256, and the two-pass variance avoids the cancellation of E[z^2] - E[z]^2.

struct Params {
    rows: u32,
    c4: u32,
    flags: u32,   // bit 0: add y
    eps: f32,
    x_period: u32,
    beta_period: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> y: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> gamma: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> beta: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> dst: array<vec4<f32>>;

fn load(row: u32, i: u32) -> vec4<f32> {
    let v = x[(row % p.x_period) * p.c4 + i];
    if ((p.flags & 1u) != 0u) {
        return v + y[row * p.c4 + i];
    }
    return v;
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let row = (wid.x + wid.y * nwg.x) * WG + lid;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.c4;
    let inv_c = 1.0 / f32(p.c4 * 4u);
    var sum = vec4<f32>(0.0);
    for (var i = 0u; i < p.c4; i++) {
        sum += load(row, i);
    }
    let mean = ((sum.x + sum.y) + (sum.z + sum.w)) * inv_c;
    var sq = vec4<f32>(0.0);
    for (var i = 0u; i < p.c4; i++) {
        let d = load(row, i) - mean;
        sq += d * d;
    }
    let variance = ((sq.x + sq.y) + (sq.z + sq.w)) * inv_c;
    let rstd = 1.0 / sqrt(variance + p.eps);
    let beta_row = (row / p.beta_period) * p.c4;
    for (var i = 0u; i < p.c4; i++) {
        dst[base + i] = (load(row, i) - mean) * rstd * gamma[i] + beta[beta_row + i];
    }
}
