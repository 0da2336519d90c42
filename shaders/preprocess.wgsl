// The bytes of stitch_resize.wgsl from host uploads: uint8 RGB images packed four bytes a word,
// one after another, each segment's `source` its byte offset.

@group(0) @binding(4) var<storage, read> pixels: array<u32>;

fn byte_at(i: u32) -> u32 {
    return (pixels[i >> 2u] >> ((i & 3u) * 8u)) & 255u;
}

fn rgb(x: u32, y: u32) -> vec3<u32> {
    let at = locate(x);
    let g = p.seg[at.x];
    let a = g.source + ((p.crop_y0 + y) * g.image_width + at.y) * 3u;
    return vec3<u32>(byte_at(a), byte_at(a + 1u), byte_at(a + 2u));
}
