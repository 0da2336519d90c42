//! `dsup-wgpu robustness`: plan on rotated views and measure how far the plan moves.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use dsup_wgpu::augment::robustness::{self, Deviation, Turn};
use dsup_wgpu::augment::rotation::{into_original_frame, window_start};
use dsup_wgpu::io::frames::{list_frames, load_panorama};
use dsup_wgpu::io::output::write_atomically;
use dsup_wgpu::Frame;

use super::args::{DeviceArgs, ModelArgs};
use super::{exit_for, prepare_folder, save_png};

#[derive(Args)]
pub struct RobustnessArgs {
    /// Folder of frame folders with all five cameras and ego.json.
    input: PathBuf,
    /// View rotations to test, degrees.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        default_value = "-30,-15,0,15,30"
    )]
    angles: Vec<f64>,
    /// Folder for robustness.json and robustness.png.
    #[arg(long)]
    output: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn run(a: RobustnessArgs) -> anyhow::Result<ExitCode> {
    let mut angles = a.angles.clone();
    for &t in &angles {
        window_start(t)?;
    }
    if !angles.contains(&0.0) {
        angles.push(0.0);
    }
    angles.sort_by(f64::total_cmp);
    angles.dedup();
    let entries = list_frames(&a.input)?;
    prepare_folder(&a.output)?;
    let engine = a.device.engine()?;
    let planner = a.model.load(&engine)?;
    let mut frames_json = Vec::new();
    let mut per_angle: Vec<Vec<(Turn, Deviation)>> = vec![Vec::new(); angles.len()];
    let mut failed = 0usize;
    for e in &entries {
        let base = match load_panorama(e, 0.0) {
            Ok(f) => f,
            Err(err) => {
                failed += 1;
                eprintln!("{}", super::printable(&format!("{}: {err}", e.id)));
                frames_json.push(serde_json::json!({"frame": e.id, "error": err.to_string()}));
                continue;
            }
        };
        let frames: Vec<Frame> = angles
            .iter()
            .map(|&t| {
                let mut f = base.clone();
                if let dsup_wgpu::FrameImages::Panorama { angle_deg, .. } = &mut f.images {
                    *angle_deg = t;
                }
                f
            })
            .collect();
        let plans = planner
            .plan(&frames)
            .with_context(|| format!("frame {}", e.id))?;
        let zero = angles.iter().position(|&t| t == 0.0).unwrap_or(0);
        let reference = plans[zero].trajectory.clone();
        let turn = robustness::classify(&reference);
        let mut rows = Vec::new();
        for (k, (&t, p)) in angles.iter().zip(&plans).enumerate() {
            let back = into_original_frame(&p.trajectory, t);
            let d = robustness::deviation(&back, &reference);
            per_angle[k].push((turn, d));
            rows.push(
                serde_json::json!({"angle_deg": t, "vocab_index": p.vocab_index, "deviation": d}),
            );
        }
        frames_json.push(serde_json::json!({"frame": e.id, "turn": turn, "plans": rows}));
    }
    let split = |k: usize, turn: Option<Turn>| {
        let devs: Vec<Deviation> = per_angle[k]
            .iter()
            .filter(|(t, _)| turn.is_none_or(|x| x == *t))
            .map(|(_, d)| *d)
            .collect();
        robustness::mean(&devs)
    };
    let means: Vec<serde_json::Value> = angles
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            serde_json::json!({"angle_deg": t, "all": split(k, None), "left": split(k, Some(Turn::Left)),
                "forward": split(k, Some(Turn::Forward)), "right": split(k, Some(Turn::Right))})
        })
        .collect();
    let count = |turn: Turn| {
        per_angle
            .first()
            .map_or(0, |v| v.iter().filter(|(t, _)| *t == turn).count())
    };
    let summary = serde_json::json!({
        "weights": a.model.weights_path(),
        "angles_deg": angles,
        "frames": frames_json,
        "mean": means,
        "counts": {"left": count(Turn::Left), "forward": count(Turn::Forward), "right": count(Turn::Right)},
        "plot": "robustness.png: x = view rotation (deg), y = mean final-pose L2 (m) from the 0-degree plan; \
                 black: all frames, blue: left turns, green: near-forward, red: right turns",
    });
    write_atomically(
        &a.output.join("robustness.json"),
        &(serde_json::to_string_pretty(&summary)? + "\n"),
    )?;
    let series: Vec<([u8; 3], Vec<Option<f32>>)> = [
        ([0, 0, 0], None),
        ([40, 90, 220], Some(Turn::Left)),
        ([30, 160, 60], Some(Turn::Forward)),
        ([220, 40, 40], Some(Turn::Right)),
    ]
    .into_iter()
    .map(|(c, turn)| {
        (
            c,
            (0..angles.len())
                .map(|k| split(k, turn).map(|d| d.final_l2))
                .collect(),
        )
    })
    .collect();
    save_png(
        &robustness::plot(&angles, &series),
        &a.output.join("robustness.png"),
    )?;
    for (k, &t) in angles.iter().enumerate() {
        if let Some(d) = split(k, None) {
            println!(
                "{t:>7.1} deg: final-pose L2 {:.3} m, mean L2 {:.3} m, heading {:.2} deg",
                d.final_l2, d.mean_l2, d.heading_deg
            );
        }
    }
    println!("wrote {}", a.output.join("robustness.json").display());
    Ok(exit_for(failed))
}
