// Post-norm residual LayerNorm over rows of C = 4*C4 channels:
//   out[r] = (z - mean(z)) / sqrt(var(z) + eps) * gamma + beta[r / beta_period],
//   z = x[r % x_period] (+ y[r])
// `x_period` lets one x (an input-independent query set) serve every batch item; a beta row per
// batch item is how the planner adds the ego-status encoding for free.
// One invocation per row. The row is read once, through texture mirrors (vec4 i at texel
// (i % MIRROR_WIDTH, i / MIRROR_WIDTH)), into C4 separate variables (`// unroll`,
// src/gpu/shader.rs), which the three passes (mean, two-pass variance, output) then share: on
// lavapipe each storage load is a per-lane loop. The two-pass variance avoids the cancellation of
// E[z^2] - E[z]^2.

struct Params {
    rows: u32,
    c4: u32,
    flags: u32,   // FLAG_ADD_Y
    eps: f32,
    x_period: u32,
    beta_period: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u; // spec
const C4: u32 = 64u; // spec

const FLAG_ADD_Y: u32 = host;

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
// mirror 1 x texel_x
// mirror 2 y texel_y
// mirror 3 gamma texel_gamma
// mirror 4 beta texel_beta
@group(0) @binding(5) var<storage, read_write> dst: array<vec4<f32>>;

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
    let x_row = (row % p.x_period) * C4;
    let y_row = row * C4;
    let add_y = flag(FLAG_ADD_Y);
    var sum = vec4<f32>(0.0);
    // unroll i < C4
    var z{i} = texel_x(x_row + {i}u);
    if (add_y) {
        z{i} += texel_y(y_row + {i}u);
    }
    sum += z{i};
    // end unroll
    let inv_c = 1.0 / f32(C4 * 4u);
    let mean = ((sum.x + sum.y) + (sum.z + sum.w)) * inv_c;
    var sq = vec4<f32>(0.0);
    // unroll i < C4
    let d{i} = z{i} - mean;
    sq += d{i} * d{i};
    // end unroll
    let variance = ((sq.x + sq.y) + (sq.z + sq.w)) * inv_c;
    let rstd = 1.0 / sqrt(variance + p.eps);
    let beta_row = (row / p.beta_period) * C4;
    // unroll i < C4
    dst[y_row + {i}u] = d{i} * rstd * texel_gamma({i}u) + texel_beta(beta_row + {i}u);
    // end unroll
}
