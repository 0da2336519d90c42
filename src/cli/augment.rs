//! `dsup-wgpu augment`: rotated (crop-and-shift) views of every frame, for training pipelines.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use dsup_wgpu::augment::rotation::{
    into_rotated_frame, max_angle_deg, window_offset, window_start,
};
use dsup_wgpu::augment::RotatedViews;
use dsup_wgpu::files::{temp_prefix, PARTIAL_SUFFIX};
use dsup_wgpu::io::frames::{list_frames, load_panorama, read_trajectory, FrameEntry};
use dsup_wgpu::io::output::write_atomically;
use dsup_wgpu::Size;

use super::args::{parse_size, DeviceArgs};
use super::{exit_for, failed_suffix, prepare_folder, save_png};

#[derive(Args)]
pub struct AugmentArgs {
    /// Folder of frame folders with CAM_L1, CAM_L0, CAM_F0, CAM_R0, CAM_R1 and ego.json.
    input: PathBuf,
    /// Rotate every frame by DEG (positive: the ego turns left).
    #[arg(
        long,
        value_name = "DEG",
        allow_hyphen_values = true,
        conflicts_with = "random"
    )]
    angle: Option<f64>,
    /// Rotate by a uniform angle in [-MAX_DEG, MAX_DEG] (with probability --prob, else 0).
    #[arg(long, value_name = "MAX_DEG")]
    random: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 1.0)]
    prob: f64,
    /// Output folder: one frame folder per input frame, usable with `infer --stitched`.
    #[arg(long)]
    output: PathBuf,
    /// Size of the written views, WxH.
    #[arg(long, value_parser = parse_size, default_value = "2048x512")]
    image_size: Size,
    #[command(flatten)]
    device: DeviceArgs,
}

/// SplitMix64 over (seed, frame index): reproducible angles whatever the frame order.
fn unit_random(seed: u64, index: u64, stream: u64) -> f64 {
    let mut z = seed
        .wrapping_add(index.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

pub fn run(a: AugmentArgs) -> anyhow::Result<ExitCode> {
    let pick: Box<dyn Fn(u64) -> f64> = match (a.angle, a.random) {
        (Some(theta), None) => {
            window_start(theta)?;
            Box::new(move |_| theta)
        }
        (None, Some(max)) => {
            if !(0.0..=max_angle_deg()).contains(&max) {
                bail!(
                    "--random {max}: must be in 0..={:.2} degrees",
                    max_angle_deg()
                );
            }
            if !(0.0..=1.0).contains(&a.prob) {
                bail!("--prob {}: must be in 0..=1", a.prob);
            }
            let (seed, prob) = (a.seed, a.prob);
            Box::new(move |i| {
                if unit_random(seed, i, 0) < prob {
                    (unit_random(seed, i, 1) * 2.0 - 1.0) * max
                } else {
                    0.0
                }
            })
        }
        _ => bail!("give --angle DEG or --random MAX_DEG"),
    };
    let entries = list_frames(&a.input)?;
    prepare_folder(&a.output)?;
    let engine = a.device.engine()?;
    let mut views = RotatedViews::new(&engine, a.image_size)?;
    let start = Instant::now();
    let (mut done, mut failed) = (0usize, 0usize);
    for (i, e) in entries.iter().enumerate() {
        let theta = pick(i as u64);
        let dir = a.output.join(&e.id);
        // Every file goes into a temporary folder, renamed into place only when all are
        // written: a failed frame leaves no folder that looks complete.
        let result = tempfile::Builder::new()
            .prefix(&temp_prefix(&dir))
            .suffix(PARTIAL_SUFFIX)
            .tempdir_in(&a.output)
            .context("cannot create a temporary folder")
            .and_then(|tmp| {
                write_view(e, theta, &mut views, tmp.path())?;
                replace_folder(tmp, &dir)
            });
        match result {
            Ok(()) => done += 1,
            Err(err) => {
                failed += 1;
                let stale = dir.exists() && std::fs::remove_dir_all(&dir).is_ok();
                let note = if stale {
                    " (its view from an earlier run was removed)"
                } else {
                    ""
                };
                eprintln!("{}", super::printable(&format!("{}: {err:#}{note}", e.id)));
            }
        }
    }
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "wrote {done} rotated views of {} frames to {} in {secs:.1} s ({:.2} images/s) on {}{}",
        entries.len(),
        a.output.display(),
        done as f64 / secs.max(1e-9),
        engine.adapter_description(),
        failed_suffix(failed)
    );
    Ok(exit_for(failed))
}

/// Renders frame `e` rotated by `theta` and writes its files into `dir`.
fn write_view(
    e: &FrameEntry,
    theta: f64,
    views: &mut RotatedViews,
    dir: &Path,
) -> anyhow::Result<()> {
    let frame = load_panorama(e, theta)?;
    let dsup_wgpu::FrameImages::Panorama { cameras, .. } = &frame.images else {
        bail!("internal: not a panorama");
    };
    let [l1, l0, f0, r0, r1] = &**cameras;
    let view = views.render(&[l1, l0, f0, r0, r1], theta)?;
    let img = image::RgbImage::from_raw(view.width as u32, view.height as u32, view.data)
        .context("view size")?;
    save_png(&img, &dir.join("stitched.png"))?;
    let ego = frame.status;
    let ego_json = serde_json::json!({"driving_command": ego.driving_command,
        "velocity": ego.velocity, "acceleration": ego.acceleration});
    write_atomically(&dir.join("ego.json"), &(ego_json.to_string() + "\n"))?;
    let info = serde_json::json!({"angle_deg": theta, "offset_px": window_offset(theta),
        "window_start_px": window_start(theta)?});
    write_atomically(&dir.join("rotation.json"), &(info.to_string() + "\n"))?;
    let gt = e.dir.join("gt_trajectory.json");
    if gt.exists() {
        let rotated = into_rotated_frame(&read_trajectory(&gt)?, theta);
        let text = serde_json::json!({"trajectory": rotated}).to_string() + "\n";
        write_atomically(&dir.join("gt_trajectory.json"), &text)?;
    }
    Ok(())
}

/// Moves the finished temporary folder to `dir`, replacing an earlier run's folder there.
fn replace_folder(tmp: tempfile::TempDir, dir: &Path) -> anyhow::Result<()> {
    if dir.exists() {
        // Out of the way first: a folder cannot be renamed over one that has files.
        let old = tempfile::Builder::new()
            .prefix(&temp_prefix(dir))
            .suffix(".old")
            .tempdir_in(dir.parent().unwrap_or(Path::new(".")))
            .context("cannot replace the earlier view")?;
        std::fs::rename(dir, old.path().join("view"))
            .with_context(|| format!("cannot replace {}", dir.display()))?;
    }
    let path = tmp.keep();
    std::fs::rename(&path, dir).with_context(|| format!("cannot write {}", dir.display()))?;
    Ok(())
}
