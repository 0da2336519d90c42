// Every frame's plan, assembled into the layout an application binds (`PlanLayout` in
// src/model/plan/output.rs documents it): [vocabulary index, score, top-k slot, candidates],
// the selected trajectory, then per candidate [vocabulary index, stage-1 score, refinement
// score], zero-padded to the frame stride. The host reads back exactly these words.

struct Params {
    k: u32,
    pose_floats: u32,
    stride: u32,
    batch: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> top_idx: array<u32>;
@group(0) @binding(2) var<storage, read> top_val: array<f32>;
@group(0) @binding(3) var<storage, read> refine_scores: array<f32>;
@group(0) @binding(4) var<storage, read> best_idx: array<u32>;
@group(0) @binding(5) var<storage, read> best_val: array<f32>;
@group(0) @binding(6) var<storage, read> best_traj: array<f32>;
@group(0) @binding(7) var<storage, read_write> plans: array<u32>;

fn word(b: u32, w: u32) -> u32 {
    let best = min(best_idx[b], p.k - 1u);
    if (w == 0u) {
        return top_idx[b * p.k + best];
    }
    if (w == 1u) {
        return bitcast<u32>(best_val[b]);
    }
    if (w == 2u) {
        return best;
    }
    if (w == 3u) {
        return p.k;
    }
    let t = w - 4u;
    if (t < p.pose_floats) {
        return bitcast<u32>(best_traj[b * p.pose_floats + t]);
    }
    let c = (t - p.pose_floats) / 3u;
    if (c >= p.k) {
        return 0u;
    }
    let i = b * p.k + c;
    switch (t - p.pose_floats) % 3u {
        case 0u: { return top_idx[i]; }
        case 1u: { return bitcast<u32>(top_val[i]); }
        default: { return bitcast<u32>(refine_scores[i]); }
    }
}

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let b = wid.x;
    if (b >= p.batch) {
        return;
    }
    for (var w = lid; w < p.stride; w += WG) {
        plans[b * p.stride + w] = word(b, w);
    }
}
