// Photometric augmentation, pass 3 of 3, run twice: the Gaussian blur's nine taps along rows
// (axis 0), then along columns (axis 1) with the solarize after it. Borders reflect (torch's
// "reflect" padding: the edge pixel is not repeated). An image drawn without blur has the
// taps 0, 0, 0, 0, 1, 0, 0, 0, 0, which give its pixels back exactly.

struct Params {
    width: u32,
    height: u32,
    images: u32,
    draw_offset: u32,
    axis: u32,
    solarize: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> draws: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> out: array<vec4<f32>>;

fn reflect_index(j: i32, n: i32) -> i32 {
    var k = j;
    if (k < 0) {
        k = -k;
    }
    if (k >= n) {
        k = 2 * (n - 1) - k;
    }
    return k;
}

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
    let x = i32((i % pixels) % p.width);
    let y = i32((i % pixels) / p.width);
    let base = image * pixels;
    var acc = vec3<f32>(0.0);
    for (var t = 0u; t < TAPS; t++) {
        let d = i32(t) - i32(TAPS / 2u);
        var at = 0u;
        if (p.axis == 0u) {
            at = u32(y) * p.width + u32(reflect_index(x + d, i32(p.width)));
        } else {
            at = u32(reflect_index(y + d, i32(p.height))) * p.width + u32(x);
        }
        acc += draw_value(image, 12u + t) * src[base + at].rgb;
    }
    if (p.solarize != 0u && draw_flag(image, 6u) != 0u) {
        acc = select(acc, vec3<f32>(1.0) - acc, acc >= vec3<f32>(0.5));
    }
    out[i] = vec4<f32>(acc, 0.0);
}
