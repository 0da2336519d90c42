// Winograd F(2x2, 3x3), input side: every 4x4 input patch d (stride 2, starting one pixel above
// and left of its 2x2 output tile) becomes V = Bᵀ d B, per channel, with
//
//   Bᵀ = [1  0 -1  0]
//        [0  1  1  0]
//        [0 -1  1  0]
//        [0  1  0 -1]
//
// Input: NHWC with C a multiple of 4, read through its texture mirror (vec4 i at texel
// (i % 1024, i / 1024), src/gpu/tensor.rs); pixels outside the image are zero (padding 1).
// Output: V as 16 matrices [tiles, C], element xi = 4 * row + col of the transformed patch, so
// that the product with the transformed weights is 16 independent GEMMs.

struct Params {
    h: u32,
    w: u32,
    c4: u32,
    tiles_w: u32,
    tiles_per_image: u32,
    tiles: u32,         // tiles in this pass
    first_image: u32,   // a pass covers images first_image .. first_image + tiles / tiles_per_image
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var src: texture_2d<f32>;
@group(0) @binding(2) var<storage, read_write> v: array<vec4<f32>>;

fn pixel(base: u32, y: i32, x: i32, c: u32) -> vec4<f32> {
    let inside = y >= 0 && y < i32(p.h) && x >= 0 && x < i32(p.w);
    let yy = u32(clamp(y, 0, i32(p.h) - 1));
    let xx = u32(clamp(x, 0, i32(p.w) - 1));
    let i = (base + yy * p.w + xx) * p.c4 + c;
    let d = textureLoad(src, vec2<u32>(i & 1023u, i >> 10u), 0);
    return select(vec4<f32>(0.0), d, inside);
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 64u;
    if (idx >= p.tiles * p.c4) {
        return;
    }
    let c = idx % p.c4;
    let t = idx / p.c4;
    let img = p.first_image + t / p.tiles_per_image;
    let r = t % p.tiles_per_image;
    let y0 = i32((r / p.tiles_w) * 2u) - 1;
    let x0 = i32((r % p.tiles_w) * 2u) - 1;
    let base = img * p.h * p.w;
    // unroll i < 4
    // unroll j < 4
    let d{i}_{j} = pixel(base, y0 + {i}, x0 + {j}, c);
    // end unroll
    // end unroll
    // unroll j < 4
    let e0_{j} = d0_{j} - d2_{j};
    let e1_{j} = d1_{j} + d2_{j};
    let e2_{j} = d2_{j} - d1_{j};
    let e3_{j} = d1_{j} - d3_{j};
    // end unroll
    let plane = p.tiles * p.c4;
    let at = t * p.c4 + c;
    // unroll i < 4
    v[({i}u * 4u + 0u) * plane + at] = e{i}_0 - e{i}_2;
    v[({i}u * 4u + 1u) * plane + at] = e{i}_1 + e{i}_2;
    v[({i}u * 4u + 2u) * plane + at] = e{i}_2 - e{i}_1;
    v[({i}u * 4u + 3u) * plane + at] = e{i}_1 - e{i}_3;
    // end unroll
}
