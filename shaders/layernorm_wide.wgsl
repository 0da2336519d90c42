// LayerNorm for wide rows (a ViT's 1024 channels): what layernorm.wgsl computes,
//   out[r] = (z - mean(z)) / sqrt(var(z) + eps) * gamma + beta[r / beta_period],
//   z = x[r % x_period] (+ y[r]),
// with a workgroup per row instead of an invocation: lane l holds vec4s l, l + WG, ... (PER of
// them, in separate variables), and the mean and the two-pass variance are summed over the
// lanes pairwise in workgroup memory, a fixed order. Keeping a whole 1024-wide row in one
// invocation's registers would spill on every GPU, so GPUs run every LayerNorm here. With
// SUBGROUPS (the device has SUBGROUP) each subgroup adds its lanes with subgroupAdd and one
// barrier combines the subgroups' totals, instead of log2(WG) barrier steps; the subgroups'
// layout within the workgroup does not matter (every lane but each subgroup's first writes 0).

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
const PER: u32 = 4u; // spec
const SUBGROUPS: bool = false; // spec
const STORAGE: bool = false; // spec

const FLAG_ADD_Y: u32 = host;

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
// mirror 3 gamma texel_gamma
// mirror 4 beta texel_beta
@group(0) @binding(5) var<storage, read_write> dst: array<vec4<f32>>;

var<workgroup> lanes: array<f32, WG>;

// With STORAGE (GPUs) x and y are read from their storage buffers instead of texture
// mirrors (gamma and beta are frozen weight textures either way).
// if !STORAGE
// mirror 1 x load_x
// mirror 2 y load_y
// else
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> y: array<vec4<f32>>;

fn load_x(i: u32) -> vec4<f32> {
    return x[i];
}

fn load_y(i: u32) -> vec4<f32> {
    return y[i];
}
// end if

// if SUBGROUPS
var<private> subgroup_lane: u32;

// The sum of every lane's `v`, seen by all lanes: per subgroup, then the subgroups' totals in
// slot order.
fn workgroup_sum(v: f32, lid: u32) -> f32 {
    let part = subgroupAdd(v);
    lanes[lid] = select(0.0, part, subgroup_lane == 0u);
    workgroupBarrier();
    var total = 0.0;
    for (var i = 0u; i < WG; i++) {
        total += lanes[i];
    }
    workgroupBarrier();
    return total;
}
// end if

// if !SUBGROUPS
// The sum of every lane's `v`, seen by all lanes.
fn workgroup_sum(v: f32, lid: u32) -> f32 {
    lanes[lid] = v;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            lanes[lid] = lanes[lid] + lanes[lid + half];
        }
        workgroupBarrier();
    }
    let total = lanes[0];
    workgroupBarrier();
    return total;
}
// end if

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    // if SUBGROUPS
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    // if SUBGROUPS
    subgroup_lane = lane;
    // end if
    // Uniform per workgroup, so every lane reaches the barriers or none does.
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let x_row = (row % p.x_period) * p.c4;
    let y_row = row * p.c4;
    let add_y = flag(FLAG_ADD_Y);
    var sum = vec4<f32>(0.0);
    // unroll i < PER
    let at{i} = lid + {i}u * WG;
    let inside{i} = at{i} < p.c4;
    var z{i} = vec4<f32>(0.0);
    if (inside{i}) {
        z{i} = load_x(x_row + at{i});
        if (add_y) {
            z{i} += load_y(y_row + at{i});
        }
    }
    sum += z{i};
    // end unroll
    let inv_c = 1.0 / f32(p.c4 * 4u);
    let mean = workgroup_sum((sum.x + sum.y) + (sum.z + sum.w), lid) * inv_c;
    var sq = vec4<f32>(0.0);
    // unroll i < PER
    let d{i} = select(vec4<f32>(0.0), z{i} - mean, inside{i});
    sq += d{i} * d{i};
    // end unroll
    let variance = workgroup_sum((sq.x + sq.y) + (sq.z + sq.w), lid) * inv_c;
    let rstd = 1.0 / sqrt(variance + p.eps);
    let beta_row = (row / p.beta_period) * p.c4;
    // unroll i < PER
    if (inside{i}) {
        dst[y_row + at{i}] = d{i} * rstd * texel_gamma(at{i}) + texel_beta(beta_row + at{i});
    }
    // end unroll
}
