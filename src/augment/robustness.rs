//! How far a plan moves when the view is rotated: the plan made on the rotated view, rotated
//! back into the original ego frame, against the plan on the unrotated view.

use serde::Serialize;

use crate::augment::rotation::wrap_angle;

/// Deviation of one rotated plan from the unrotated one (both in the original ego frame).
#[derive(Copy, Clone, Debug, Default, PartialEq, Serialize)]
pub struct Deviation {
    /// Distance between the final poses, metres.
    pub final_l2: f32,
    /// Mean distance over all poses, metres.
    pub mean_l2: f32,
    /// Absolute difference of the final headings, degrees.
    pub heading_deg: f32,
}

/// Compares `plan` with `reference` pose by pose, `(x, y, heading)` each, over the shorter of
/// the two; all zero when either is empty.
pub fn deviation(plan: &[[f32; 3]], reference: &[[f32; 3]]) -> Deviation {
    let n = plan.len().min(reference.len());
    if n == 0 {
        return Deviation::default();
    }
    let dist = |a: &[f32; 3], b: &[f32; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let mean_l2 = plan
        .iter()
        .zip(reference)
        .map(|(a, b)| dist(a, b))
        .sum::<f32>()
        / n as f32;
    let (a, b) = (&plan[n - 1], &reference[n - 1]);
    Deviation {
        final_l2: dist(a, b),
        mean_l2,
        heading_deg: wrap_angle(a[2] - b[2]).abs().to_degrees(),
    }
}

/// NAVTEST-style split by the final heading of the unrotated plan (at 4 s): beyond +-30 degrees
/// is a turn.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Turn {
    /// Final heading above +30 degrees.
    Left,
    /// Final heading within +-30 degrees (also an empty plan).
    Forward,
    /// Final heading below -30 degrees.
    Right,
}

/// The [`Turn`] of an unrotated plan, from the heading of its last pose.
pub fn classify(reference: &[[f32; 3]]) -> Turn {
    let h = reference
        .last()
        .map_or(0.0, |p| wrap_angle(p[2]).to_degrees());
    if h > 30.0 {
        Turn::Left
    } else if h < -30.0 {
        Turn::Right
    } else {
        Turn::Forward
    }
}

/// Mean deviation over a set of frames.
pub fn mean(devs: &[Deviation]) -> Option<Deviation> {
    if devs.is_empty() {
        return None;
    }
    let n = devs.len() as f32;
    Some(Deviation {
        final_l2: devs.iter().map(|d| d.final_l2).sum::<f32>() / n,
        mean_l2: devs.iter().map(|d| d.mean_l2).sum::<f32>() / n,
        heading_deg: devs.iter().map(|d| d.heading_deg).sum::<f32>() / n,
    })
}

/// A line chart of `series` (each: colour and one y per x) over `xs`, axes through zero; the
/// caller describes the axes in words (no fonts here).
pub fn plot(xs: &[f64], series: &[([u8; 3], Vec<Option<f32>>)]) -> image::RgbImage {
    let (w, h, pad) = (640u32, 400u32, 40.0f32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let (x0, x1) = xs
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    let ymax = series
        .iter()
        .flat_map(|(_, ys)| ys.iter().flatten())
        .fold(0.0f32, |m, &y| m.max(y))
        .max(1e-3);
    let px = |x: f64| pad + ((x - x0) / (x1 - x0).max(1e-9)) as f32 * (w as f32 - 2.0 * pad);
    let py = |y: f32| h as f32 - pad - y / ymax * (h as f32 - 2.0 * pad);
    let mut dot = |x: f32, y: f32, c: [u8; 3], r: i32| {
        for dx in -r..=r {
            for dy in -r..=r {
                let (u, v) = (x as i32 + dx, y as i32 + dy);
                if u >= 0 && v >= 0 && (u as u32) < w && (v as u32) < h {
                    img.put_pixel(u as u32, v as u32, image::Rgb(c));
                }
            }
        }
    };
    for i in 0..=1000 {
        let t = i as f32 / 1000.0;
        dot(pad + t * (w as f32 - 2.0 * pad), py(0.0), [0, 0, 0], 0);
        dot(
            px(0.0f64.clamp(x0, x1)),
            pad + t * (h as f32 - 2.0 * pad),
            [0, 0, 0],
            0,
        );
    }
    for &x in xs {
        for k in 0..6 {
            dot(px(x), py(0.0) + k as f32, [0, 0, 0], 0);
        }
    }
    for (color, ys) in series {
        let pts: Vec<(f32, f32)> = xs
            .iter()
            .zip(ys)
            .filter_map(|(&x, y)| y.map(|y| (px(x), py(y))))
            .collect();
        for pair in pts.windows(2) {
            let ((ax, ay), (bx, by)) = (pair[0], pair[1]);
            let steps = ((bx - ax).abs().max((by - ay).abs()) as usize).max(1);
            for s in 0..=steps {
                let t = s as f32 / steps as f32;
                dot(ax + (bx - ax) * t, ay + (by - ay) * t, *color, 1);
            }
        }
        for &(x, y) in &pts {
            dot(x, y, *color, 3);
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deviation_and_split() {
        let a = vec![[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let b = vec![[1.0, 1.0, 0.0], [2.0, 3.0, 0.6]];
        let d = deviation(&b, &a);
        assert!((d.final_l2 - 3.0).abs() < 1e-6 && (d.mean_l2 - 2.0).abs() < 1e-6);
        assert!((d.heading_deg - 0.6f32.to_degrees()).abs() < 1e-4);
        assert_eq!(classify(&[[0.0, 0.0, 0.6]]), Turn::Left);
        assert_eq!(classify(&[[0.0, 0.0, -0.6]]), Turn::Right);
        assert_eq!(classify(&[[0.0, 0.0, 0.1]]), Turn::Forward);
        assert_eq!(mean(&[d, Deviation::default()]).unwrap().final_l2, 1.5);
        let img = plot(
            &[-30.0, 0.0, 30.0],
            &[([255, 0, 0], vec![Some(1.0), Some(0.0), None])],
        );
        assert_eq!(img.dimensions(), (640, 400));
    }
}
