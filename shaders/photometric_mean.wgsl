// Photometric augmentation, pass 1 of 3: each image's partial sums of the grey value its
// colour jitter's contrast blends towards (the grey of the colour after the operations drawn
// before the contrast), one sum per workgroup over a slice of the image's pixels.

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

const WG: u32 = 256u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> draws: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> partials: array<f32>;

var<workgroup> sums: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let chunk = wid.x;
    let image = wid.y;
    let pixels = p.width * p.height;
    let per = (pixels + p.chunks - 1u) / p.chunks;
    let start = chunk * per;
    let end = min(start + per, pixels);
    var sum = 0.0;
    for (var i = start + lid; i < end; i += WG) {
        let c = src[image * pixels + i].rgb;
        sum += grey(jitter(image, c, true, 0.0));
    }
    sums[lid] = sum;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half /= 2u) {
        if (lid < half) {
            sums[lid] += sums[lid + half];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        partials[image * p.chunks + chunk] = sums[0];
    }
}
