// Photometric augmentation, pass 2 of 3: every pixel's colour jitter (its four operations in
// the drawn order, the contrast towards the image's grey mean from pass 1) and greyscale.

struct Params {
    width: u32,
    height: u32,
    images: u32,
    draw_offset: u32,
    chunks: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> draws: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> partials: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    let pixels = p.width * p.height;
    if (i >= pixels * p.images) {
        return;
    }
    let image = i / pixels;
    var total = 0.0;
    for (var k = 0u; k < p.chunks; k++) {
        total += partials[image * p.chunks + k];
    }
    let mean = total / f32(pixels);
    var c = jitter(image, src[i].rgb, false, mean);
    if (draw_flag(image, 5u) != 0u) {
        c = vec3<f32>(grey(c));
    }
    out[i] = vec4<f32>(c, 0.0);
}
