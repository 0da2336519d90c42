// Space-to-depth for a stride-2 convolution over few channels (the ResNet stem): each 2x2 block
// of input pixels becomes one pixel of 4*C channels, ordered (row in block, column in block,
// channel). Block (by, bx) covers pixel rows 2*by - shift .. 2*by - shift + 1 (likewise for
// columns); pixels outside the image are zero. A stride-2 k x k conv over the input is then a
// stride-1 ceil(k/2) x ceil(k/2) conv over the blocks with three times the channels per tap,
// which lavapipe runs about twice as fast as the 7x7 stem with one texel per tap (see
// src/kernels/space_to_depth.rs).
//
// Input [batch, in_h, in_w, 4] (the first C channels used) through its texture mirror (vec4 i at
// texel (i % MIRROR_WIDTH, i / MIRROR_WIDTH)); output [batch, out_h, out_w, OUT_C4 * 4], zero-padded channels.

struct Params {
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    batch: u32,
    shift: u32,
    _pad0: u32,
    _pad1: u32,
}

const C: u32 = 3u; // spec
const OUT_C4: u32 = 3u; // spec
const WG: u32 = 64u; // spec

const STORAGE: bool = false; // spec

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

// With STORAGE (GPUs) the activations are read from their storage buffers instead of
// texture mirrors, so nothing is copied into a texture before this kernel runs.
// if !STORAGE
// mirror 1 src load_src
// else
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;

fn load_src(i: u32) -> vec4<f32> {
    return src[i];
}
// end if

fn pixel(img: u32, y: i32, x: i32) -> vec4<f32> {
    if (y < 0 || x < 0 || y >= i32(p.in_h) || x >= i32(p.in_w)) {
        return vec4<f32>(0.0);
    }
    let i = (img * p.in_h + u32(y)) * p.in_w + u32(x);
    return load_src(i);
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let block = (wid.x + wid.y * nwg.x) * WG + lid;
    let plane = p.out_h * p.out_w;
    if (block >= p.batch * plane) {
        return;
    }
    let img = block / plane;
    let r = block % plane;
    let y0 = i32(2u * (r / p.out_w)) - i32(p.shift);
    let x0 = i32(2u * (r % p.out_w)) - i32(p.shift);
    let px = array<vec4<f32>, 4>(
        pixel(img, y0, x0),
        pixel(img, y0, x0 + 1),
        pixel(img, y0 + 1, x0),
        pixel(img, y0 + 1, x0 + 1),
    );
    var packed = array<f32, 16>();
    for (var q = 0u; q < 4u; q++) {
        for (var c = 0u; c < C; c++) {
            packed[q * C + c] = px[q][c];
        }
    }
    for (var j = 0u; j < OUT_C4; j++) {
        dst[block * OUT_C4 + j] = vec4<f32>(
            packed[4u * j],
            packed[4u * j + 1u],
            packed[4u * j + 2u],
            packed[4u * j + 3u],
        );
    }
}
