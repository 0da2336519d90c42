
// Appended to the photometric kernels: one image's draw, and the colour operations of
// torchvision's tensor ColorJitter, RandomGrayscale and RandomSolarize on an RGB pixel in
// [0, 1], in the same float32 arithmetic (each blend clamped to [0, 1]).
//
// A draw is DRAW_WORDS words in `draws` (kernels::photometric::PhotoDraw::words):
//   0 jitter applied, 1..4 the jitter's four operations in order (0 brightness, 1 contrast,
//   2 saturation, 3 hue), 5 greyscale, 6 solarize (flags as 0/1 bit patterns), 8..11 the
//   brightness, contrast and saturation factors and the hue shift, 12..20 the blur's taps.

const DRAW_WORDS: u32 = 32u;
const TAPS: u32 = 9u;

fn draw_flag(image: u32, i: u32) -> u32 {
    return bitcast<u32>(draws[(p.draw_offset + image) * DRAW_WORDS + i]);
}

fn draw_value(image: u32, i: u32) -> f32 {
    return draws[(p.draw_offset + image) * DRAW_WORDS + i];
}

fn grey(c: vec3<f32>) -> f32 {
    return 0.2989 * c.r + 0.587 * c.g + 0.114 * c.b;
}

fn blend(a: vec3<f32>, b: vec3<f32>, ratio: f32) -> vec3<f32> {
    return clamp(ratio * a + (1.0 - ratio) * b, vec3<f32>(0.0), vec3<f32>(1.0));
}

fn rgb_to_hsv(c: vec3<f32>) -> vec3<f32> {
    let maxc = max(max(c.r, c.g), c.b);
    let minc = min(min(c.r, c.g), c.b);
    let flat = maxc == minc;
    let cr = maxc - minc;
    let s = cr / select(maxc, 1.0, flat);
    let divisor = select(cr, 1.0, flat);
    let rc = (maxc - c.r) / divisor;
    let gc = (maxc - c.g) / divisor;
    let bc = (maxc - c.b) / divisor;
    var h = 0.0;
    if (maxc == c.r) {
        h = bc - gc;
    } else if (maxc == c.g) {
        h = 2.0 + rc - bc;
    } else {
        h = 4.0 + gc - rc;
    }
    let shifted = h / 6.0 + 1.0;
    return vec3<f32>(shifted - floor(shifted), s, maxc);
}

fn hsv_to_rgb(hsv: vec3<f32>) -> vec3<f32> {
    let h6 = hsv.x * 6.0;
    let whole = floor(h6);
    let f = h6 - whole;
    let sector = u32(whole) % 6u;
    let s = hsv.y;
    let v = hsv.z;
    let a = clamp(v * (1.0 - s), 0.0, 1.0);
    let b = clamp(v * (1.0 - s * f), 0.0, 1.0);
    let t = clamp(v * (1.0 - s * (1.0 - f)), 0.0, 1.0);
    switch sector {
        case 0u: { return vec3<f32>(v, t, a); }
        case 1u: { return vec3<f32>(b, v, a); }
        case 2u: { return vec3<f32>(a, v, t); }
        case 3u: { return vec3<f32>(a, b, v); }
        case 4u: { return vec3<f32>(t, a, v); }
        default: { return vec3<f32>(v, a, b); }
    }
}

fn shift_hue(c: vec3<f32>, shift: f32) -> vec3<f32> {
    let hsv = rgb_to_hsv(c);
    let h = hsv.x + shift;
    return hsv_to_rgb(vec3<f32>(h - floor(h), hsv.y, hsv.z));
}

// The jitter's operations of `image` up to (not including) the contrast when `before_contrast`
// (the colour whose grey mean the contrast blends towards), else all of them with `mean`.
fn jitter(image: u32, c0: vec3<f32>, before_contrast: bool, mean: f32) -> vec3<f32> {
    var c = c0;
    if (draw_flag(image, 0u) == 0u) {
        return c;
    }
    for (var k = 1u; k <= 4u; k++) {
        let op = draw_flag(image, k);
        if (op == 0u) {
            c = blend(c, vec3<f32>(0.0), draw_value(image, 8u));
        } else if (op == 1u) {
            if (before_contrast) {
                return c;
            }
            c = blend(c, vec3<f32>(mean), draw_value(image, 9u));
        } else if (op == 2u) {
            c = blend(c, vec3<f32>(grey(c)), draw_value(image, 10u));
        } else {
            c = shift_hue(c, draw_value(image, 11u));
        }
    }
    return c;
}
