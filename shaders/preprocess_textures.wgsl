// The bytes of stitch_resize.wgsl from an application's textures, one per segment (unused
// bindings hold a 1x1 placeholder). An 8-bit unorm texel arrives as byte / 255 and is turned
// back into its byte; an sRGB view decodes to linear light on load, so it is encoded again
// first. Either way the byte is recovered exactly: neighbouring bytes lie at least 1/255 (sRGB
// near black: 1/3295) apart after the conversion, far beyond its rounding. BGRA views load as
// RGBA.

@group(0) @binding(4) var cam0: texture_2d<f32>;
@group(0) @binding(5) var cam1: texture_2d<f32>;
@group(0) @binding(6) var cam2: texture_2d<f32>;
@group(0) @binding(7) var cam3: texture_2d<f32>;
@group(0) @binding(8) var cam4: texture_2d<f32>;

fn srgb_encode(linear: vec3<f32>) -> vec3<f32> {
    let low = linear * 12.92;
    let high = 1.055 * pow(max(linear, vec3<f32>(0.0031308)), vec3<f32>(1.0 / 2.4)) - 0.055;
    return select(high, low, linear <= vec3<f32>(0.0031308));
}

fn texel(s: u32, at: vec2<i32>) -> vec4<f32> {
    switch s {
        case 0u: { return textureLoad(cam0, at, 0); }
        case 1u: { return textureLoad(cam1, at, 0); }
        case 2u: { return textureLoad(cam2, at, 0); }
        case 3u: { return textureLoad(cam3, at, 0); }
        default: { return textureLoad(cam4, at, 0); }
    }
}

fn rgb(x: u32, y: u32) -> vec3<u32> {
    let at = locate(x);
    var v = texel(at.x, vec2<i32>(i32(at.y), i32(p.crop_y0 + y))).rgb;
    if (p.seg[at.x].source == 1u) {
        v = srgb_encode(v);
    }
    return vec3<u32>(round(clamp(v, vec3<f32>(0.0), vec3<f32>(1.0)) * 255.0));
}
