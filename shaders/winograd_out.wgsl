// Winograd F(m x m, 3x3), output side: the XI = (m + 2)^2 GEMM results m of a tile become its
// m x m outputs Y = Aᵀ m A, followed by the convolution's epilogue: + bias (+ residual) (ReLU).
// The tile size TILE and the transform (`fn transform`) come from the file that follows this one
// in the kernel's source: winograd_out_f4.wgsl or winograd_out_f2.wgsl.
//
// m is read through its texture mirror as XI matrices [tiles, out_c4] (vec4 i at texel
// (i % MIRROR_WIDTH, i / MIRROR_WIDTH)), and so is the residual (NHWC like the output): on
// lavapipe one texel fetch costs far less than four storage loads. The bias of the
// invocation's four channels is loaded once. The output is NHWC with out_c a multiple of 4,
// written a vec4 at a time; tile pixels past the image edge are not written.

struct Params {
    h: u32,
    w: u32,
    out_c: u32,
    out_c4: u32,
    tiles_w: u32,
    tiles_per_image: u32,
    tiles: u32,         // tiles in this pass
    flags: u32,         // FLAG_RESIDUAL, FLAG_RELU
    first_image: u32,   // a pass covers images first_image .. first_image + tiles / tiles_per_image
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const FLAG_RESIDUAL: u32 = host;
const FLAG_RELU: u32 = host;

const STORAGE: bool = false; // spec

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> dst: array<vec4<f32>>;

// With STORAGE (GPUs) the activations are read from their storage buffers instead of
// texture mirrors, so nothing is copied into a texture before this kernel runs.
// if !STORAGE
// mirror 1 m load_m
// mirror 3 residual load_residual
// else
@group(0) @binding(1) var<storage, read> m: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> residual: array<vec4<f32>>;

fn load_m(i: u32) -> vec4<f32> {
    return m[i];
}

fn load_residual(i: u32) -> vec4<f32> {
    return residual[i];
}
// end if

fn product(xi: u32, at: u32) -> vec4<f32> {
    return load_m(xi * p.tiles * p.out_c4 + at);
}

fn put4(v: vec4<f32>, b: vec4<f32>, base: u32, y: u32, x: u32, c4: u32) {
    if (y >= p.h || x >= p.w) {
        return;
    }
    let at = (base + y * p.w + x) * p.out_c4 + c4;
    var r = v + b;
    if (flag(FLAG_RESIDUAL)) {
        r = r + load_residual(at);
    }
    if (flag(FLAG_RELU)) {
        r = max(r, vec4<f32>(0.0));
    }
    dst[at] = r;
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 64u;
    if (idx >= p.tiles * p.out_c4) {
        return;
    }
    let c4 = idx % p.out_c4;
    let t = idx / p.out_c4;
    let img = p.first_image + t / p.tiles_per_image;
    let r = t % p.tiles_per_image;
    let y0 = (r / p.tiles_w) * TILE;
    let x0 = (r % p.tiles_w) * TILE;
    let b = vec4<f32>(bias[c4 * 4u], bias[c4 * 4u + 1u], bias[c4 * 4u + 2u], bias[c4 * 4u + 3u]);
    transform(t * p.out_c4 + c4, b, img * p.h * p.w, y0, x0, c4);
}
