//! A picture of a plan: the front camera beside a top-down grid with the top-k candidates in a
//! faint colour and the chosen trajectory on top, labelled with the frame id, the score, a
//! legend and a metre scale.

use image::{imageops, Rgb, RgbImage as Canvas};

use crate::io::glyphs::{draw_text, text_width};
use crate::model::{Plan, RgbImage};

const CANDIDATE: [u8; 3] = [90, 160, 255];
const PLANNED: [u8; 3] = [255, 70, 50];
const LABEL: [u8; 3] = [225, 228, 232];
const FONT_SCALE: u32 = 2;
/// Length of the scale bar, metres.
const SCALE_BAR_M: f32 = 10.0;

const PANEL: u32 = 480;
/// Metres shown: x (forward) from -10 to 60, y (left) from -35 to 35.
const X_MIN: f32 = -10.0;
const SPAN: f32 = 70.0;

fn to_px(x: f32, y: f32) -> (f32, f32) {
    let s = PANEL as f32 / SPAN;
    // Forward is up, left is left.
    (PANEL as f32 / 2.0 - y * s, PANEL as f32 - (x - X_MIN) * s)
}

fn blend(c: &mut Canvas, x: i64, y: i64, color: [u8; 3], alpha: f32) {
    if x < 0 || y < 0 || x >= i64::from(c.width()) || y >= i64::from(c.height()) {
        return;
    }
    let p = c.get_pixel_mut(x as u32, y as u32);
    for (v, c) in p.0.iter_mut().zip(color) {
        *v = (f32::from(*v) * (1.0 - alpha) + f32::from(c) * alpha) as u8;
    }
}

fn line(c: &mut Canvas, a: (f32, f32), b: (f32, f32), color: [u8; 3], alpha: f32, width: i64) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as i64).max(1);
    for i in 0..=steps {
        let t = i as f32 / steps as f32;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        for dx in -(width / 2)..=(width / 2) {
            for dy in -(width / 2)..=(width / 2) {
                blend(c, x as i64 + dx, y as i64 + dy, color, alpha);
            }
        }
    }
}

fn polyline(c: &mut Canvas, traj: &[[f32; 3]], color: [u8; 3], alpha: f32, width: i64) {
    let mut prev = to_px(0.0, 0.0);
    for p in traj {
        let next = to_px(p[0], p[1]);
        line(c, prev, next, color, alpha, width);
        prev = next;
    }
}

/// The frame id, the score and the chosen index at the top; the legend and the scale bar at
/// the bottom.
fn labels(grid: &mut Canvas, plan: &Plan, frame_id: &str) {
    let line_h = i64::from((crate::io::glyphs::HEIGHT + 4) * FONT_SCALE);
    draw_text(grid, 8, 8, &format!("FRAME {frame_id}"), LABEL, FONT_SCALE);
    let score = format!("SCORE {:.3}  INDEX {}", plan.score, plan.vocab_index);
    draw_text(grid, 8, 8 + line_h, &score, LABEL, FONT_SCALE);
    let bottom = i64::from(PANEL) - 8 - line_h;
    let swatch = |g: &mut Canvas, y: i64, color: [u8; 3], width: i64| {
        line(
            g,
            (8.0, y as f32 + 6.0),
            (32.0, y as f32 + 6.0),
            color,
            1.0,
            width,
        );
    };
    swatch(grid, bottom - line_h, CANDIDATE, 1);
    let candidates = format!("TOP-{} CANDIDATES", plan.top_k.len());
    draw_text(grid, 40, bottom - line_h, &candidates, LABEL, FONT_SCALE);
    swatch(grid, bottom, PLANNED, 3);
    draw_text(grid, 40, bottom, "PLAN", LABEL, FONT_SCALE);
    // The scale bar: SCALE_BAR_M metres at the grid's scale, with end ticks.
    let bar = SCALE_BAR_M * PANEL as f32 / SPAN;
    let right = PANEL as f32 - 12.0;
    let y = bottom as f32 + 6.0;
    line(grid, (right - bar, y), (right, y), LABEL, 1.0, 3);
    for x in [right - bar, right] {
        line(grid, (x, y - 5.0), (x, y + 5.0), LABEL, 1.0, 1);
    }
    let text = format!("{SCALE_BAR_M:.0} M");
    let w = i64::from(text_width(&text, FONT_SCALE));
    let centre = (right - bar / 2.0) as i64;
    draw_text(
        grid,
        centre - w / 2,
        bottom - line_h,
        &text,
        LABEL,
        FONT_SCALE,
    );
}

/// Draws `plan` (with `top_k` trajectories looked up by `vocabulary`) beside `front`, labelled
/// with `frame_id`.
pub fn render(
    plan: &Plan,
    vocabulary: impl Fn(usize) -> Option<Vec<[f32; 3]>>,
    front: Option<&RgbImage>,
    frame_id: &str,
) -> Canvas {
    let mut grid = Canvas::from_pixel(PANEL, PANEL, Rgb([24, 26, 30]));
    for m in (-30..=60).step_by(10) {
        let v = m as f32;
        line(
            &mut grid,
            to_px(v, -35.0),
            to_px(v, 35.0),
            [70, 74, 80],
            1.0,
            1,
        );
        line(
            &mut grid,
            to_px(-10.0, v),
            to_px(60.0, v),
            [70, 74, 80],
            1.0,
            1,
        );
    }
    for c in &plan.top_k {
        if let Some(t) = vocabulary(c.vocab_index) {
            polyline(&mut grid, &t, CANDIDATE, 0.35, 1);
        }
    }
    polyline(&mut grid, &plan.trajectory, PLANNED, 1.0, 3);
    // The ego vehicle: a small box at the origin, pointing up.
    let (ox, oy) = to_px(0.0, 0.0);
    for dx in -4..=4 {
        for dy in -8..=8 {
            blend(
                &mut grid,
                ox as i64 + dx,
                oy as i64 + dy,
                [240, 240, 240],
                1.0,
            );
        }
    }
    labels(&mut grid, plan, frame_id);
    let Some(front) =
        front.and_then(|f| Canvas::from_raw(f.width as u32, f.height as u32, f.data.clone()))
    else {
        return grid;
    };
    let cam_w = (PANEL as f32 * front.width() as f32 / front.height() as f32) as u32;
    let cam = imageops::resize(&front, cam_w.max(1), PANEL, imageops::FilterType::Triangle);
    let mut out = Canvas::new(cam.width() + PANEL, PANEL);
    imageops::replace(&mut out, &cam, 0, 0);
    imageops::replace(&mut out, &grid, i64::from(cam.width()), 0);
    out
}
