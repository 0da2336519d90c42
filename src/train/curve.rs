//! The loss curve a run draws at its end: each loss term against the step, on one linear axis
//! from 0, with a legend, as an RGB image (no plotting crate, the overlay's bitmap font).

use image::{Rgb, RgbImage};

use crate::io::glyphs::{draw_text, text_width, HEIGHT};

/// The terms drawn, in the order of a history row, with their colours.
pub const SERIES: [(&str, [u8; 3]); 6] = [
    ("total", [20, 20, 20]),
    ("first_ori", [31, 119, 180]),
    ("first_aug", [255, 127, 14]),
    ("soft", [44, 160, 44]),
    ("refine_ori", [214, 39, 40]),
    ("refine_aug", [148, 103, 189]),
];

const WIDTH: u32 = 960;
const HEIGHT_PX: u32 = 540;
const MARGIN: u32 = 60;

/// The curve of `history` (step, the six terms in [`SERIES`] order), drawn in step order;
/// non-finite values are left out.
pub fn render(history: &[(u64, [f32; 6])]) -> RgbImage {
    let mut sorted = history.to_vec();
    sorted.sort_by_key(|h| h.0);
    let history = sorted.as_slice();
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT_PX, Rgb([255, 255, 255]));
    let (x0, y0) = (MARGIN as i64, (HEIGHT_PX - MARGIN) as i64);
    let (x1, y1) = ((WIDTH - 20) as i64, 30i64);
    let top = history
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0f32, f32::max)
        .max(1e-6);
    let first = history.iter().map(|h| h.0).min().unwrap_or(0);
    let last = history
        .iter()
        .map(|h| h.0)
        .max()
        .unwrap_or(0)
        .max(first + 1);
    let grey = [190, 190, 190];
    line(&mut img, (x0, y0), (x1, y0), grey);
    line(&mut img, (x0, y0), (x0, y1), grey);
    let label = |img: &mut RgbImage, x: i64, y: i64, text: &str| {
        draw_text(img, x, y, text, [60, 60, 60], 1);
    };
    for i in 0..=4 {
        let v = top * i as f32 / 4.0;
        let y = y0 - (y0 - y1) * i / 4;
        line(&mut img, (x0 - 4, y), (x0, y), grey);
        let text = format!("{v:.3}");
        label(&mut img, x0 - 8 - text_width(&text, 1) as i64, y - 3, &text);
    }
    for (x, step) in [(x0, first), (x1, last)] {
        let text = step.to_string();
        label(&mut img, x - text_width(&text, 1) as i64 / 2, y0 + 8, &text);
    }
    label(&mut img, (x0 + x1) / 2 - 12, y0 + 24, "step");
    let at = |step: u64, v: f32| -> (i64, i64) {
        let fx = (step - first) as f64 / (last - first) as f64;
        let fy = (v / top) as f64;
        (
            x0 + (fx * (x1 - x0) as f64).round() as i64,
            y0 - (fy * (y0 - y1) as f64).round() as i64,
        )
    };
    for (s, (name, colour)) in SERIES.iter().enumerate() {
        let mut prev: Option<(i64, i64)> = None;
        for (step, v) in history {
            if !v[s].is_finite() {
                prev = None;
                continue;
            }
            let p = at(*step, v[s]);
            if let Some(q) = prev {
                line(&mut img, q, p, *colour);
            } else {
                img_dot(&mut img, p, *colour);
            }
            prev = Some(p);
        }
        let ly = y1 + s as i64 * (HEIGHT as i64 + 6);
        let lx = x1 - 110;
        line(&mut img, (lx, ly + 3), (lx + 16, ly + 3), *colour);
        draw_text(&mut img, lx + 22, ly, name, *colour, 1);
    }
    img
}

fn img_dot(img: &mut RgbImage, (x, y): (i64, i64), colour: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(colour));
    }
}

/// A one-pixel line (Bresenham).
fn line(img: &mut RgbImage, (mut x, mut y): (i64, i64), (x1, y1): (i64, i64), colour: [u8; 3]) {
    let (dx, dy) = ((x1 - x).abs(), -(y1 - y).abs());
    let (sx, sy) = (if x < x1 { 1 } else { -1 }, if y < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        img_dot(img, (x, y), colour);
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_falling_total_is_drawn_from_the_top_left_down() {
        let history: Vec<(u64, [f32; 6])> = (1..=50)
            .map(|s| (s, [10.0 / s as f32, 1.0, 1.0, 1.0, 1.0, f32::NAN]))
            .collect();
        let img = render(&history);
        let black = |x: u32, y: u32| img.get_pixel(x, y).0 == SERIES[0].1;
        // The first point is at the top of the axis, the last near its bottom.
        assert!(black(MARGIN, 30));
        assert!((HEIGHT_PX - MARGIN - 20..HEIGHT_PX - MARGIN).any(|y| black(WIDTH - 20, y)));
    }
}
