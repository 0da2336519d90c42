// The teacher's exponential moving average over a page of the flat parameter buffers, with the
// official update's arithmetic (`teacher.mul_(m).add_(student, alpha=1 - m)`), every tensor of
// the page (frozen ones included, as the official loop over all parameters does):
//   teacher = teacher * m + student * (1 - m)
// over the vec4s [start4, start4 + len4). With m = 0 it is the copy the official update makes of
// a ResNet's BatchNorm statistics.

struct Params {
    len4: u32,
    momentum: f32,
    one_minus_momentum: f32,
    start4: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> teacher: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> student: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let at = (wid.x + wid.y * nwg.x) * WG + lid;
    if (at >= p.len4) {
        return;
    }
    let i = p.start4 + at;
    teacher[i] = teacher[i] * p.momentum + student[i] * p.one_minus_momentum;
}
