//! The command-line product on the committed demo model and frames.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::cli::{copy_frame, dsup, root, scores_agree, scratch, text};

fn dsup_with(args: &[&str], env: &[(&str, &Path)]) -> Output {
    let env: Vec<(&str, &std::ffi::OsStr)> = env.iter().map(|(k, v)| (*k, v.as_os_str())).collect();
    common::cli::dsup_with(args, &env)
}

#[test]
fn demo_end_to_end_with_overlays() {
    let out = scratch("demo");
    let plans = out.join("plans.jsonl");
    let overlays = out.join("overlays");
    let o = dsup(&[
        "infer",
        "examples/frames",
        "--output",
        plans.to_str().unwrap(),
        "--overlay",
        overlays.to_str().unwrap(),
        "--with-topk",
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&plans)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    for (l, id) in lines.iter().zip(["0001", "0002", "0003"]) {
        assert_eq!(l["frame"], id);
        assert!(l["vocab_index"].as_u64().unwrap() < 1024);
        assert_eq!(l["trajectory"].as_array().unwrap().len(), 40);
        assert_eq!(l["trajectory"][0].as_array().unwrap().len(), 3);
        assert_eq!(l["top_k"].as_array().unwrap().len(), 64);
        let png = overlays.join(format!("{id}.png"));
        let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        assert!(img.width() > 480 && img.height() == 480);
    }
    // Nothing half-written left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
    assert!(text(&o.stderr).contains("planned 3 of 3 frames"));
}

#[test]
fn the_output_does_not_depend_on_threads_or_batches() {
    let run = |extra: &[&str]| {
        let mut args = vec!["infer", "examples/frames", "--with-topk"];
        args.extend_from_slice(extra);
        let o = dsup(&args);
        assert!(o.status.success(), "{extra:?}: {}", text(&o.stderr));
        o.stdout
    };
    let one = run(&["--jobs", "1"]);
    assert_eq!(text(&one).lines().count(), 3);
    for extra in [
        &["--jobs", "3"][..],
        &["--jobs", "2", "--batch", "2"],
        &["--batch", "3"],
    ] {
        assert_eq!(run(extra), one, "{extra:?}");
    }
    let o = dsup(&["infer", "examples/frames", "--jobs", "0"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn csv_is_a_flat_table() {
    let o = dsup(&["infer", "examples/frames", "--format", "csv"]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let s = text(&o.stdout);
    let rows: Vec<&str> = s.lines().collect();
    assert_eq!(
        rows[0],
        "frame,vocab_index,score,pose,time_s,x,y,heading,error"
    );
    assert_eq!(rows.len(), 1 + 3 * 40);
    assert!(rows[1].starts_with("0001,") && rows[1].split(',').count() == 9);
    assert!(rows[40].contains(",39,4.0,"));
}

#[test]
fn bad_frames_are_reported_and_the_rest_planned() {
    let dir = scratch("bad");
    let good = root().join("examples/frames/0001");
    copy_frame(&good, &dir.join("a_good"));
    copy_frame(&good, &dir.join("b_corrupt"));
    std::fs::write(
        dir.join("b_corrupt/CAM_F0.jpg"),
        &std::fs::read(good.join("CAM_F0.jpg")).unwrap()[..5000],
    )
    .unwrap();
    copy_frame(&good, &dir.join("c_missing"));
    std::fs::remove_file(dir.join("c_missing/CAM_R0.jpg")).unwrap();
    copy_frame(&good, &dir.join("d_ego"));
    std::fs::write(
        dir.join("d_ego/ego.json"),
        r#"{"driving_command":[0,1,0],"velocity":[1,0],"acceleration":[0,0]}"#,
    )
    .unwrap();
    copy_frame(&good, &dir.join("e_good"));
    let o = dsup(&["infer", dir.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "stderr: {}", text(&o.stderr));
    let lines: Vec<serde_json::Value> = text(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let ids: Vec<&str> = lines.iter().map(|l| l["frame"].as_str().unwrap()).collect();
    assert_eq!(ids, ["a_good", "b_corrupt", "c_missing", "d_ego", "e_good"]);
    assert!(lines[0]["vocab_index"].is_u64() && lines[4]["vocab_index"].is_u64());
    assert_eq!(lines[0]["vocab_index"], lines[4]["vocab_index"]);
    let err = |i: usize| lines[i]["error"].as_str().unwrap_or("").to_string();
    assert!(err(1).contains("CAM_F0"), "{}", err(1));
    assert!(err(2).contains("CAM_R0"), "{}", err(2));
    assert!(err(3).contains("driving_command"), "{}", err(3));
    let stderr = text(&o.stderr);
    assert!(
        stderr.contains("b_corrupt") && stderr.contains("3 failed"),
        "{stderr}"
    );

    let o = dsup(&["infer", dir.to_str().unwrap(), "--fail-fast"]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        text(&o.stdout).lines().count(),
        2,
        "stops after the first failure"
    );
}

#[test]
fn bad_weights_are_one_clear_line() {
    let dir = scratch("weights");
    let bytes = std::fs::read(root().join("weights/demo.safetensors")).unwrap();
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    for path in [
        truncated.to_str().unwrap(),
        "Cargo.toml",
        "no/such/file.safetensors",
    ] {
        let o = dsup(&["infer", "examples/frames", "--weights", path]);
        assert_eq!(o.status.code(), Some(2));
        let stderr = text(&o.stderr);
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(errors.len(), 1, "{stderr}");
        assert!(errors[0].contains(path), "{stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn info_lists_adapters_and_the_model() {
    let o = dsup(&["info", "--weights", "weights/demo.safetensors"]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let s = text(&o.stdout);
    assert!(
        s.contains("adapters:") && s.contains("max storage binding"),
        "{s}"
    );
    assert!(s.contains("vocabulary 1024 x 40 poses, top-64"), "{s}");
    assert!(s.contains("parameters") && s.contains("GPU memory"), "{s}");
}

/// `infer examples/frames` (its records without `made_by`) and `info`, with
/// `LP_NATIVE_VECTOR_WIDTH` set to `width` or removed.
fn at_vector_width(width: Option<&str>) -> (Vec<serde_json::Value>, String) {
    let run = |args: &[&str]| {
        let mut cmd = common::cli::command(args);
        match width {
            Some(w) => cmd.env("LP_NATIVE_VECTOR_WIDTH", w),
            None => cmd.env_remove("LP_NATIVE_VECTOR_WIDTH"),
        };
        let o = cmd.output().expect("run dsup-wgpu");
        assert!(o.status.success(), "stderr: {}", text(&o.stderr));
        o
    };
    let plans = text(&run(&["infer", "examples/frames"]).stdout)
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("made_by");
            v
        })
        .collect();
    (plans, text(&run(&["info"]).stdout))
}

#[test]
fn llvmpipe_runs_at_the_chosen_vector_width_and_plans_the_same() {
    let (chosen, info) = at_vector_width(None);
    let Some(line) = info
        .lines()
        .find(|l| l.contains("llvmpipe") && l.contains("Vulkan"))
    else {
        return; // another adapter: the width is llvmpipe's only
    };
    // An AMD CPU with AVX-512 gets 512-bit code unless the user says otherwise.
    let wide = dsup_wgpu::gpu::widen_by_default();
    assert_eq!(line.contains("512 bits"), wide, "{info}");
    let (narrow, narrow_info) = at_vector_width(Some("256"));
    assert!(
        narrow_info.contains("256 bits") && narrow_info.contains("as set"),
        "{narrow_info}"
    );
    assert_eq!(chosen.len(), 3);
    for (a, b) in chosen.iter().zip(&narrow) {
        assert_eq!(a["vocab_index"], b["vocab_index"], "{a} against {b}");
        assert_eq!(a["trajectory"], b["trajectory"]);
        let (sa, sb) = (a["score"].as_f64().unwrap(), b["score"].as_f64().unwrap());
        assert!(scores_agree(sa, sb), "score {sa} against {sb}");
    }
}

#[test]
fn expanded_shaders_are_dumped_on_request() {
    let dir = scratch("shaders");
    let o = dsup_with(
        &["info", "--weights", "weights/demo.safetensors"],
        &[("DSUP_DUMP_SHADERS", &dir)],
    );
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let dumped: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert!(dumped.len() >= 10, "{} shaders dumped", dumped.len());
    // The texture GEMM, plain or with subgroup-shared rows (llvmpipe with SUBGROUP).
    assert!(dumped
        .iter()
        .any(|p| p.to_string_lossy().contains("matmul_tex")));
    for path in &dumped {
        // What the driver compiles: host constants filled in, unroll blocks expanded.
        let source = std::fs::read_to_string(path).unwrap();
        let left = |marker: &str| source.lines().any(|l| l.trim_start().starts_with(marker));
        assert!(
            !source.contains("= host;") && !left("// unroll") && !left("// end unroll"),
            "{}",
            path.display()
        );
        naga::front::wgsl::parse_str(&source)
            .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&source)));
    }
}

#[test]
fn unknown_backend_lists_the_choices() {
    let o = dsup(&["info", "--backend", "nonsense"]);
    assert_eq!(o.status.code(), Some(2));
    let stderr = text(&o.stderr);
    assert!(
        stderr.contains("vulkan") && stderr.contains("metal") && stderr.contains("dx12"),
        "{stderr}"
    );
}

#[test]
fn tuning_is_named_and_a_bad_class_lists_the_choices() {
    let o = dsup(&["info", "--tuning", "tpu"]);
    assert_eq!(o.status.code(), Some(2));
    let stderr = text(&o.stderr);
    assert!(stderr.contains("llvmpipe, software or gpu"), "{stderr}");
    let o = dsup(&[
        "info",
        "--weights",
        "weights/demo.safetensors",
        "--tuning",
        "gpu",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let stdout = text(&o.stdout);
    assert!(
        stdout.contains("tuning: Gpu (workgroup-memory GEMMs, convs and attention: yes"),
        "{stdout}"
    );
}

#[test]
fn augment_writes_views_that_infer_plans_like_rotate() {
    let out = scratch("augment");
    let views = out.join("views");
    let o = dsup(&[
        "augment",
        "examples/frames",
        "--angle",
        "-12.5",
        "--image-size",
        "512x128",
        "--output",
        views.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    assert!(text(&o.stderr).contains("images/s"));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(views.join("0002/rotation.json")).unwrap())
            .unwrap();
    assert_eq!(info["angle_deg"], -12.5);
    assert_eq!(info["offset_px"], -417);
    let img = image::open(views.join("0002/stitched.png")).unwrap();
    assert_eq!((img.width(), img.height()), (512, 128));

    // The written views, planned with --stitched, give exactly the --rotate plans.
    let a = dsup(&["infer", views.to_str().unwrap(), "--stitched"]);
    let b = dsup(&["infer", "examples/frames", "--rotate", "-12.5"]);
    assert!(
        a.status.success() && b.status.success(),
        "{} {}",
        text(&a.stderr),
        text(&b.stderr)
    );
    let parse = |o: &Output| -> Vec<serde_json::Value> {
        text(&o.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let (pa, pb) = (parse(&a), parse(&b));
    assert_eq!(pa.len(), 3);
    for (x, y) in pa.iter().zip(&pb) {
        assert_eq!(x["vocab_index"], y["vocab_index"]);
        assert_eq!(x["trajectory"], y["trajectory"]);
        assert_eq!(y["rotation_deg"], -12.5);
        assert_eq!(y["trajectory_original"].as_array().unwrap().len(), 40);
    }

    let r = dsup(&[
        "augment",
        "examples/frames",
        "--random",
        "30",
        "--seed",
        "7",
        "--prob",
        "0.5",
        "--image-size",
        "512x128",
        "--output",
        out.join("random").to_str().unwrap(),
    ]);
    assert!(r.status.success(), "stderr: {}", text(&r.stderr));
    let bad = dsup(&[
        "augment",
        "examples/frames",
        "--angle",
        "70",
        "--output",
        out.join("bad").to_str().unwrap(),
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        text(&bad.stderr).contains("outside"),
        "{}",
        text(&bad.stderr)
    );
    let bad = dsup(&["infer", "examples/frames", "--rotate", "-80"]);
    assert_eq!(bad.status.code(), Some(2));
}

#[test]
fn augment_at_zero_degrees_writes_the_official_model_input() {
    // The JPEG cameras, decoded as NAVSIM's Pillow does, cropped, stitched and resized as the
    // feature builder does: the SHA-256 of tools/make_jpeg_fixtures.py --model-inputs.
    use sha2::Digest;
    let out = scratch("official");
    let o = dsup(&[
        "augment",
        "examples/frames",
        "--angle",
        "0",
        "--image-size",
        "2048x512",
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("tests/fixtures/camera_input/manifest.json")).unwrap(),
    )
    .unwrap();
    for frame in ["0001", "0002", "0003"] {
        let img = image::open(out.join(frame).join("stitched.png"))
            .unwrap()
            .to_rgb8();
        let hash: String = sha2::Sha256::digest(img.as_raw())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(hash, manifest[frame].as_str().unwrap(), "frame {frame}");
    }
}

#[test]
fn robustness_report_and_plot() {
    let out = scratch("robustness");
    let o = dsup(&[
        "robustness",
        "examples/frames",
        "--angles",
        "-20,0,20",
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("robustness.json")).unwrap())
            .unwrap();
    assert_eq!(summary["angles_deg"].as_array().unwrap().len(), 3);
    assert_eq!(summary["frames"].as_array().unwrap().len(), 3);
    let zero = &summary["mean"][1];
    assert_eq!(zero["angle_deg"], 0.0);
    assert_eq!(
        zero["all"]["final_l2"], 0.0,
        "the 0-degree plan is its own reference"
    );
    let counts = &summary["counts"];
    let total = ["left", "forward", "right"]
        .iter()
        .map(|k| counts[k].as_u64().unwrap())
        .sum::<u64>();
    assert_eq!(total, 3);
    let png = image::open(out.join("robustness.png")).unwrap();
    assert_eq!((png.width(), png.height()), (640, 400));
}

#[test]
fn shards_together_are_the_whole_run() {
    let whole = dsup(&["infer", "examples/frames"]);
    assert!(whole.status.success(), "stderr: {}", text(&whole.stderr));
    let mut lines: Vec<String> = Vec::new();
    let mut sizes = Vec::new();
    for k in 0..2 {
        let shard = format!("{k}/2");
        let o = dsup(&["infer", "examples/frames", "--shard", &shard]);
        assert!(o.status.success(), "stderr: {}", text(&o.stderr));
        let part: Vec<String> = text(&o.stdout).lines().map(str::to_owned).collect();
        sizes.push(part.len());
        lines.extend(part);
    }
    // Every second frame of the sorted list, from 0 and from 1.
    assert_eq!(sizes, [2, 1]);
    lines.sort();
    let mut want: Vec<String> = text(&whole.stdout).lines().map(str::to_owned).collect();
    want.sort();
    assert_eq!(lines, want);
    // More shards than frames: an empty shard is not a failure.
    let empty = dsup(&["infer", "examples/frames", "--shard", "5/6"]);
    assert!(empty.status.success(), "stderr: {}", text(&empty.stderr));
    assert!(text(&empty.stdout).is_empty());
    for bad in ["2/2", "1/0", "x/3", "3"] {
        let o = dsup(&["infer", "examples/frames", "--shard", bad]);
        assert!(!o.status.success(), "--shard {bad} accepted");
        assert!(
            text(&o.stderr).contains("shard") || text(&o.stderr).contains("K/N"),
            "{}",
            text(&o.stderr)
        );
    }
}

#[test]
fn the_first_run_on_an_adapter_says_later_runs_reuse_the_caches() {
    let cache = scratch("first-run-cache");
    let env = [("DSUP_WGPU_CACHE_DIR", cache.as_path())];
    let args = ["info", "--weights", "weights/demo.safetensors"];
    let first = dsup_with(&args, &env);
    assert!(first.status.success(), "{}", text(&first.stderr));
    let second = dsup_with(&args, &env);
    assert!(second.status.success(), "{}", text(&second.stderr));
    let notice = "first run on this adapter";
    if std::fs::read_dir(&cache).map_or(0, |d| d.count()) == 0 {
        // No driver pipeline cache on this backend: nothing to reuse, nothing said.
        assert!(
            !text(&first.stderr).contains(notice),
            "{}",
            text(&first.stderr)
        );
        return;
    }
    assert!(
        text(&first.stderr).contains(notice),
        "{}",
        text(&first.stderr)
    );
    assert!(
        !text(&second.stderr).contains(notice),
        "{}",
        text(&second.stderr)
    );
}
