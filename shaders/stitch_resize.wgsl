// Camera images -> the backbone input: crop each camera, place the crops side by side, resize
// with OpenCV's INTER_LINEAR uint8 arithmetic, divide by 255. The output is channels-last with
// a zero fourth channel, ready for the vec4 stem conv. Where the bytes come from is the
// variant's business: preprocess.wgsl reads packed RGB from a buffer, preprocess_textures.wgsl
// reads an application's textures; each defines `rgb(x, y)` and this file is prepended to it.
//
// The resize follows cv::resize for 8-bit images: per-column source index and 11-bit weights
// (computed on the CPU in f64 as OpenCV does, passed in `coeffs`), a horizontal pass in integers,
// and the vertical pass of OpenCV's SIMD path: ((b0 * (h0 >> 4)) >> 16 + (b1 * (h1 >> 4)) >> 16
// + 2) >> 2. At 2x, 4x and 8x this is exactly the rounded mean of a 2x2 block.
//
// The stitched strip is described by up to five segments; `x_origin` shifts the window over it,
// which is how the panoramic crop-and-shift reuses this kernel.

struct Segment {
    source: u32,       // buffer variant: byte offset of the image; textures: 1 for an sRGB view
    image_width: u32,  // its width in pixels
    crop_x0: u32,      // first column of the crop
    width: u32,        // columns of the crop
}

struct Params {
    out_w: u32,
    out_h: u32,
    src_w: u32,        // width of the resized window
    src_h: u32,
    segments: u32,
    crop_y0: u32,      // first row of every crop
    x_origin: u32,     // window start within the stitched strip
    out_offset: u32,   // in vec4 (pixels)
    seg: array<Segment, 5>,
}

const WG: u32 = 64u; // spec

@group(0) @binding(0) var<uniform> p: Params;
// [x_index, x_weight0, x_weight1] (out_w each), then [y_index, y_weight0, y_weight1] (out_h each)
@group(0) @binding(1) var<storage, read> coeffs: array<u32>;
@group(0) @binding(2) var<storage, read> to_unit: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<vec4<f32>>;

// The segment holding window column `x`, and the image column there.
fn locate(x: u32) -> vec2<u32> {
    var col = p.x_origin + x;
    var s = 0u;
    loop {
        if (s + 1u >= p.segments || col < p.seg[s].width) {
            break;
        }
        col -= p.seg[s].width;
        s += 1u;
    }
    return vec2<u32>(s, p.seg[s].crop_x0 + col);
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let id = (wid.x + wid.y * nwg.x) * WG + lid;
    if (id >= p.out_w * p.out_h) {
        return;
    }
    let ox = id % p.out_w;
    let oy = id / p.out_w;
    let sx = coeffs[ox];
    let a0 = coeffs[p.out_w + ox];
    let a1 = coeffs[2u * p.out_w + ox];
    let rows = 3u * p.out_w;
    let sy = coeffs[rows + oy];
    let b0 = coeffs[rows + p.out_h + oy];
    let b1 = coeffs[rows + 2u * p.out_h + oy];
    let sx1 = min(sx + 1u, p.src_w - 1u);
    let sy1 = min(sy + 1u, p.src_h - 1u);
    let top = (rgb(sx, sy) * a0 + rgb(sx1, sy) * a1) >> vec3<u32>(4u);
    let bottom = (rgb(sx, sy1) * a0 + rgb(sx1, sy1) * a1) >> vec3<u32>(4u);
    let v = min(((top * b0) >> vec3<u32>(16u)) + ((bottom * b1) >> vec3<u32>(16u)) + 2u, vec3<u32>(1023u)) >> vec3<u32>(2u);
    let c = min(v, vec3<u32>(255u));
    dst[p.out_offset + id] = vec4<f32>(to_unit[c.x], to_unit[c.y], to_unit[c.z], 0.0);
}
