// Winograd F(m x m, 3x3), input side: every (m + 2) x (m + 2) input patch d (stride m, starting
// one pixel above and left of its m x m output tile) becomes V = Bᵀ d B, per channel. The tile
// size TILE and the transform itself (`fn transform`) come from the file that follows this one
// in the kernel's source: winograd_in_f4.wgsl (F(4x4), 36 products) or winograd_in_f2.wgsl
// (F(2x2), 16).
//
// Input: NHWC with C a multiple of 4, read through its texture mirror (vec4 i at texel
// (i % MIRROR_WIDTH, i / MIRROR_WIDTH), src/gpu/tensor.rs); pixels outside the image are zero (padding 1).
// Output: V as XI = (m + 2)^2 matrices [tiles, C], element xi = (m + 2) * row + col of the
// transformed patch, so that the product with the transformed weights is XI independent GEMMs.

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

const STORAGE: bool = false; // spec

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
// V keeps a buffer even where the GEMM reads it through its mirror: storing it as texels made
// this transform 40% slower on llvmpipe, more than the mirror's copy costs.
@group(0) @binding(2) var<storage, read_write> v: array<vec4<f32>>;

fn store_v(i: u32, value: vec4<f32>) {
    v[i] = value;
}

fn pixel(base: u32, y: i32, x: i32, c: u32) -> vec4<f32> {
    let inside = y >= 0 && y < i32(p.h) && x >= 0 && x < i32(p.w);
    let yy = u32(clamp(y, 0, i32(p.h) - 1));
    let xx = u32(clamp(x, 0, i32(p.w) - 1));
    let i = (base + yy * p.w + xx) * p.c4 + c;
    return select(vec4<f32>(0.0), load_src(i), inside);
}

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
    let y0 = i32((r / p.tiles_w) * TILE) - 1;
    let x0 = i32((r % p.tiles_w) * TILE) - 1;
    transform(img * p.h * p.w, y0, x0, c, t * p.c4 + c, p.tiles * p.c4);
}
