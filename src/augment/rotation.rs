//! The official crop-and-shift rotation. The span from the centre of CAM_L1 to the centre of
//! CAM_R1 in the five-camera panorama (6016 pixels, see `camera`) is taken as 180 degrees, and a
//! rotation by `theta` (positive: the ego turns left) moves the window by
//! `int(6016 / 180 * theta)` pixels toward the left cameras. Trajectories rotate with it.

use nalgebra::{Rotation2, Vector2};

use crate::camera::{CAMERA_SIZE, CENTRED_WINDOW, PANORAMA_WIDTH, WINDOW_WIDTH};
use crate::error::{Error, Result};

/// Pixels the official code treats as 180 degrees: from the centre of the first panorama camera
/// to the centre of the last.
pub const HALF_VIEW: f64 = (PANORAMA_WIDTH - CAMERA_SIZE.width) as f64;

/// The window shift for `theta_deg`, truncated toward zero as Python's `int` does.
pub fn window_offset(theta_deg: f64) -> i64 {
    (HALF_VIEW / 180.0 * theta_deg).trunc() as i64
}

/// Largest |theta| whose window stays inside the panorama.
pub fn max_angle_deg() -> f64 {
    CENTRED_WINDOW as f64 * 180.0 / HALF_VIEW
}

/// First panorama column of the window for `theta_deg`, or an error when the window would leave
/// the panorama.
pub fn window_start(theta_deg: f64) -> Result<usize> {
    let start = CENTRED_WINDOW as i64 - window_offset(theta_deg);
    if !theta_deg.is_finite() || start < 0 || start as usize + WINDOW_WIDTH > PANORAMA_WIDTH {
        return Err(Error::RotationOutOfRange {
            angle_deg: theta_deg,
            max_deg: max_angle_deg(),
        });
    }
    Ok(start as usize)
}

/// Wraps an angle into [-pi, pi).
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let w = a - two_pi * ((a + std::f32::consts::PI) / two_pi).floor();
    // Rounding can land exactly on +pi.
    if w >= std::f32::consts::PI {
        w - two_pi
    } else {
        w
    }
}

/// Rotates `(x, y, heading)` poses by `angle_rad` about the ego origin; headings are wrapped to
/// [-pi, pi).
pub fn rotate_trajectory(poses: &[[f32; 3]], angle_rad: f32) -> Vec<[f32; 3]> {
    let r = Rotation2::new(angle_rad);
    poses
        .iter()
        .map(|&[x, y, h]| {
            let p = r * Vector2::new(x, y);
            [p.x, p.y, wrap_angle(h + angle_rad)]
        })
        .collect()
}

/// A trajectory in the ego frame as the network sees it after a `theta_deg` view rotation
/// (the official target transform: rotate by -theta).
pub fn into_rotated_frame(poses: &[[f32; 3]], theta_deg: f64) -> Vec<[f32; 3]> {
    rotate_trajectory(poses, -(theta_deg.to_radians() as f32))
}

/// The inverse of [`into_rotated_frame`]: a plan made on the rotated view, back in the original
/// ego frame.
pub fn into_original_frame(poses: &[[f32; 3]], theta_deg: f64) -> Vec<[f32; 3]> {
    rotate_trajectory(poses, theta_deg.to_radians() as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_truncate_toward_zero() {
        assert_eq!(HALF_VIEW, 6016.0);
        assert_eq!(window_offset(30.0), 1002);
        assert_eq!(window_offset(-30.0), -1002);
        // 6016/180 * 0.1 = 3.342: truncated, not rounded.
        assert_eq!(window_offset(0.1), 3);
        assert_eq!(window_offset(-0.1), -3);
        assert_eq!(window_start(0.0).unwrap(), 1920);
        assert_eq!(window_start(30.0).unwrap(), 918);
        assert_eq!(window_start(-30.0).unwrap(), 2922);
    }

    #[test]
    fn window_limits() {
        let m = max_angle_deg();
        assert!(window_start(m).is_ok() && window_start(-m).is_ok());
        let err = window_start(60.0).unwrap_err().to_string();
        assert!(err.contains("outside") && err.contains("57.4"), "{err}");
        assert!(window_start(-61.0).is_err() && window_start(f64::NAN).is_err());
    }

    #[test]
    fn rotation_round_trip_and_wrap() {
        let traj = vec![[1.0, 0.5, 0.1], [10.0, -2.0, 3.0], [-1.0, 4.0, -3.1]];
        for theta in [-30.0, -7.5, 0.0, 12.0, 45.0] {
            let back = into_original_frame(&into_rotated_frame(&traj, theta), theta);
            for (a, b) in traj.iter().zip(&back) {
                assert!((a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5);
                assert!(wrap_angle(a[2] - b[2]).abs() < 1e-5);
            }
        }
        // Turning left by 90 degrees: forward becomes right in the rotated frame.
        let r = into_rotated_frame(&[[10.0, 0.0, 0.0]], 90.0);
        assert!((r[0][0]).abs() < 1e-5 && (r[0][1] + 10.0).abs() < 1e-4);
        assert!((r[0][2] + std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        for a in [-10.0f32, -3.2, 3.2, std::f32::consts::PI, 7.0] {
            let w = wrap_angle(a);
            assert!(
                (-std::f32::consts::PI..std::f32::consts::PI).contains(&w),
                "{a} -> {w}"
            );
        }
    }
}
