//! `dsup-wgpu train` end to end on a data folder made here (five PNG cameras, ego status,
//! ground truth, labels and three rotations per sample), with the step fixture's small R34
//! student and teacher as weight files without metadata (the image size given, or implied by
//! the image tokens):
//! - `--dump-step` gives the loss terms and gradients of the library's trainer fed with an
//!   independent CPU cut of each view (the panorama window and OpenCV's resize), the data's
//!   labels and the rotated ground truths; the teacher after the step is the EMA of the
//!   `--start-epoch`'s momentum;
//! - a run resumed from its checkpoint writes the bytes of the uninterrupted run;
//! - a diverging run stops with a named error, its last checkpoint left as it was.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use common::cli::{dsup, scratch, text};
use dsup_wgpu::camera::panorama::window_offset;
use dsup_wgpu::camera::PANORAMA_WIDTH;
use dsup_wgpu::kernels::optim::ema_momentum;
use dsup_wgpu::model::weights::WeightFile;
use dsup_wgpu::train::config::from_weights;
use dsup_wgpu::train::data::{validate, CAMERAS};
use dsup_wgpu::train::schedule::Schedule;
use dsup_wgpu::train::step::{TrainConfig, Trainer, VIEWS};
use dsup_wgpu::Size;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use common::{engine, Rng};

const METRICS: [&str; 8] = [
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
];
const IMAGE: Size = Size::new(128, 64);
const VOCAB: usize = 100;
const ANGLES: [[f64; 3]; 2] = [[10.0, -7.5, 0.0], [0.0, 25.0, -30.0]];
const W: usize = 1920;
const H: usize = 1080;

fn fixture() -> Vec<u8> {
    std::fs::read(common::cli::root().join("tests/fixtures/training/step.safetensors")).unwrap()
}

/// The fixture's `prefix.*` tensors as a weight file with the official names, no metadata,
/// and every BatchNorm's step counter at 7 (int64, as PyTorch saves it).
fn weights_file(bytes: &[u8], prefix: &str, path: &Path) {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let seven = 7i64.to_le_bytes();
    let mut views: Vec<(String, TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .filter_map(|(name, t)| Some((name.strip_prefix(&format!("{prefix}."))?.to_owned(), t)))
        .collect();
    let counters: Vec<String> = views
        .iter()
        .filter_map(|(n, _)| {
            Some(format!(
                "{}.num_batches_tracked",
                n.strip_suffix(".running_mean")?
            ))
        })
        .collect();
    for name in counters {
        views.push((name, TensorView::new(Dtype::I64, vec![], &seven).unwrap()));
    }
    std::fs::write(
        path,
        safetensors::serialize(views, None::<HashMap<String, String>>).unwrap(),
    )
    .unwrap();
}

fn scores_file(path: &Path, rng: &mut Rng) -> Vec<f32> {
    let values: Vec<Vec<f32>> = METRICS.iter().map(|_| rng.vec(VOCAB, 0.0, 1.0)).collect();
    let views: Vec<(String, TensorView<'_>)> = METRICS
        .iter()
        .zip(&values)
        .map(|(m, v)| {
            let t = TensorView::new(Dtype::F32, vec![VOCAB], bytemuck::cast_slice(v)).unwrap();
            (m.to_string(), t)
        })
        .collect();
    std::fs::write(
        path,
        safetensors::serialize(views, None::<HashMap<String, String>>).unwrap(),
    )
    .unwrap();
    values.concat()
}

/// The five cameras of sample `s`: smooth gradients with noise, different per camera.
fn cameras(s: usize) -> Vec<Vec<u8>> {
    let mut rng = Rng::new(900 + s as u64);
    (0..5)
        .map(|c| {
            let mut img = vec![0u8; W * H * 3];
            for y in 0..H {
                for x in 0..W {
                    let base = [
                        (x / 8 + c * 40) % 256,
                        (y / 5 + s * 60) % 256,
                        ((x + y) / 12) % 256,
                    ];
                    for k in 0..3 {
                        let noise = (rng.next_u64() % 24) as usize;
                        img[(y * W + x) * 3 + k] = ((base[k] + noise) % 256) as u8;
                    }
                }
            }
            img
        })
        .collect()
}

/// Writes the two samples; returns the data folder.
fn data_folder(root: &Path) -> PathBuf {
    let data = root.join("data");
    let mut rng = Rng::new(77);
    for (s, angles) in ANGLES.iter().enumerate() {
        let dir = data.join(format!("sample_{s}"));
        std::fs::create_dir_all(&dir).unwrap();
        for (name, pixels) in CAMERAS.iter().zip(cameras(s)) {
            image::RgbImage::from_raw(W as u32, H as u32, pixels)
                .unwrap()
                .save(dir.join(format!("{name}.png")))
                .unwrap();
        }
        let command = if s == 0 { [0, 1, 0, 0] } else { [1, 0, 0, 0] };
        let ego = serde_json::json!({"driving_command": command, "velocity": [6.5 + s as f32, 0.1],
            "acceleration": [0.3, -0.05 * s as f32]});
        std::fs::write(dir.join("ego.json"), ego.to_string()).unwrap();
        let poses: Vec<[f32; 3]> = (1..=8)
            .map(|i| {
                [
                    1.7 * i as f32,
                    (0.05 + 0.1 * s as f32) * i as f32,
                    0.02 * i as f32,
                ]
            })
            .collect();
        std::fs::write(
            dir.join("gt_trajectory.json"),
            serde_json::json!({ "trajectory": poses }).to_string(),
        )
        .unwrap();
        scores_file(&dir.join("scores.safetensors"), &mut rng);
        let mut list = Vec::new();
        for (r, angle) in angles.iter().enumerate() {
            let file = format!("rot{r}.safetensors");
            scores_file(&dir.join(&file), &mut rng);
            list.push(serde_json::json!({"rot": angle, "scores": file}));
        }
        std::fs::write(
            dir.join("rotations.json"),
            serde_json::Value::from(list).to_string(),
        )
        .unwrap();
    }
    data
}

/// The view of `theta` as the official pipeline makes it: the panorama of the five cropped
/// cameras, the window shifted by the rotation, then OpenCV's INTER_LINEAR to 128x64 (a 32x16
/// reduction: the rounded mean of the two middle rows and columns of each block), / 255.
fn cpu_view(cams: &[Vec<u8>], theta: f64) -> Vec<f32> {
    let cols = [(0, W), (416, W - 832), (0, W), (416, W - 832), (0, W)];
    let start = (1920 - window_offset(theta)) as usize;
    let pixel = |y: usize, x: usize, k: usize| -> u32 {
        // Panorama column x of cropped row y.
        let mut x = x;
        for (cam, &(x0, w)) in cams.iter().zip(&cols) {
            if x < w {
                return u32::from(cam[((y + 28) * W + x0 + x) * 3 + k]);
            }
            x -= w;
        }
        unreachable!("inside the panorama of {PANORAMA_WIDTH} columns")
    };
    let (rx, ry) = (4096 / IMAGE.width, 1024 / IMAGE.height);
    let mut out = Vec::with_capacity(IMAGE.pixels() * 4);
    for oy in 0..IMAGE.height {
        for ox in 0..IMAGE.width {
            let (y, x) = (oy * ry + ry / 2 - 1, start + ox * rx + rx / 2 - 1);
            for k in 0..3 {
                let sum = pixel(y, x, k)
                    + pixel(y, x + 1, k)
                    + pixel(y + 1, x, k)
                    + pixel(y + 1, x + 1, k);
                out.push(((sum + 2) >> 2) as f32 / 255.0);
            }
            out.push(0.0);
        }
    }
    out
}

fn tensors(path: &Path) -> HashMap<String, Vec<f32>> {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .filter(|(_, t)| t.dtype() == Dtype::F32)
        .map(|(n, t)| (n, bytemuck::pod_collect_to_vec(t.data())))
        .collect()
}

fn relative(got: &[f32], want: &[f32]) -> f64 {
    let (mut d, mut n) = (0f64, 0f64);
    for (g, w) in got.iter().zip(want) {
        d += (*g as f64 - *w as f64).powi(2);
        n += (*w as f64).powi(2);
    }
    (d / n.max(1e-30)).sqrt()
}

fn train(args: &[&str]) -> std::process::Output {
    // No image size: the files' 8 image tokens imply 128x64 (a 2:1 grid of 2x4).
    let mut all = vec!["train", "--topk", "16", "--batch", "2"];
    all.extend_from_slice(args);
    dsup(&all)
}

#[test]
fn train_dumps_the_step_of_the_library_trainer_on_the_data_folder() {
    let root = scratch("train-cli-dump");
    let data = data_folder(&root);
    let bytes = fixture();
    let (student, teacher) = (
        root.join("student.safetensors"),
        root.join("teacher.safetensors"),
    );
    weights_file(&bytes, "param", &student);
    weights_file(&bytes, "teacher", &teacher);
    let run = root.join("run");
    let dump = root.join("dump.safetensors");
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let o = train(&[
        "--data",
        &s(&data),
        "--student",
        &s(&student),
        "--teacher",
        &s(&teacher),
        "--out",
        &s(&run),
        "--steps",
        "1",
        "--start-epoch",
        "4",
        "--lr",
        "7.5e-5",
        "--no-photometric",
        "--image-size",
        "128x64",
        "--dump-step",
        &s(&dump),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));

    // The library's trainer, fed independently.
    let e = engine();
    let wf = WeightFile::open(&student).unwrap();
    let (model, resnet) = from_weights(&wf, Some(IMAGE), Some(16)).unwrap();
    let cfg = TrainConfig {
        model,
        resnet,
        batch: 2,
        adam: dsup_wgpu::kernels::optim::AdamConfig::new(7.5e-5),
        page_limit: e.limits().max_storage_buffer_binding_size as usize / 4,
        photometric: false,
    };
    let trainer = Trainer::new(e, cfg).unwrap();
    let twf = WeightFile::open(&teacher).unwrap();
    trainer
        .upload(e, &trainer.params, |en| wf.take(&en.name, &en.shape))
        .unwrap();
    trainer
        .upload(e, &trainer.teacher, |en| twf.take(&en.name, &en.shape))
        .unwrap();
    let samples = validate(&data, VOCAB, VIEWS - 1).unwrap();
    let order = Schedule::new(2, 2, 4, 0).unwrap().batch_of(1);
    let inputs = trainer.inputs();
    let mut images = vec![Vec::new(); VIEWS];
    let mut teacher_image = Vec::new();
    let (mut status, mut truths) = (Vec::new(), vec![Vec::new(); VIEWS]);
    let mut labels = vec![vec![0f32; 8 * 2 * VOCAB]; VIEWS];
    for (slot, &i) in order.iter().enumerate() {
        let sample = &samples[i];
        let cams = cameras(i);
        teacher_image.extend(cpu_view(&cams, 0.0));
        let angles = [0.0, ANGLES[i][0], ANGLES[i][1], ANGLES[i][2]];
        for v in 0..VIEWS {
            images[v].extend(cpu_view(&cams, angles[v]));
            let file = if v == 0 {
                sample.dir.join("scores.safetensors")
            } else {
                sample.rotations[v - 1].scores.clone()
            };
            let t = tensors(&file);
            for (m, key) in dsup_wgpu::train::head::HEADS[..8].iter().enumerate() {
                labels[v][(m * 2 + slot) * VOCAB..][..VOCAB].copy_from_slice(&t[*key]);
            }
            let gt = if v == 0 {
                sample.ground_truth().unwrap()
            } else {
                sample.rotated_ground_truth(v - 1).unwrap()
            };
            truths[v].extend(gt.iter().flatten());
        }
        let ego: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(sample.dir.join("ego.json")).unwrap())
                .unwrap();
        for key in ["driving_command", "velocity", "acceleration"] {
            status.extend(
                ego[key]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap() as f32),
            );
        }
    }
    let write =
        |t: &dsup_wgpu::gpu::GpuTensor, v: &[f32]| e.write(t, 0, bytemuck::cast_slice(v)).unwrap();
    write(&inputs.teacher_image, &teacher_image);
    write(&inputs.status, &status);
    for v in 0..VIEWS {
        write(&inputs.images[v], &images[v]);
        write(&inputs.labels[v], &labels[v]);
        write(&inputs.ground_truth[v], &truths[v]);
    }
    let momentum = ema_momentum(4, true);
    let terms = trainer.step(e, 1, momentum).unwrap();

    let dumped = tensors(&dump);
    for (name, want) in [
        ("total", terms.total),
        ("first_ori", terms.first_ori),
        ("first_aug", terms.first_aug),
        ("soft", terms.soft),
        ("refine_ori", terms.refine_ori),
        ("refine_aug", terms.refine_aug),
    ] {
        let got = dumped[&format!("loss.{name}")][0];
        assert!(
            (got - want).abs() <= 1e-6 * want.abs().max(1.0),
            "loss.{name}: {got} against {want}"
        );
    }
    let mut trained = 0;
    for (entry, want) in trainer.download(e, &trainer.grads).unwrap() {
        if !entry.group.is_trained() {
            assert!(!dumped.contains_key(&format!("grad.{}", entry.name)));
            continue;
        }
        let got = &dumped[&format!("grad.{}", entry.name)];
        let err = relative(got, &want);
        assert!(err <= 1e-6, "grad.{}: relative error {err}", entry.name);
        trained += 1;
    }
    assert!(trained > 100, "{trained} gradients");
    // The run's teacher: the EMA at epoch 4's momentum, what the trainer's teacher holds.
    let saved = tensors(&run.join("teacher.safetensors"));
    for (entry, want) in trainer.download(e, &trainer.teacher).unwrap() {
        let err = relative(&saved[&entry.name], &want);
        assert!(err <= 1e-6, "teacher {}: {err}", entry.name);
    }
    // The step counters go on from the starting weights': 7, then four forwards.
    let saved_bytes = std::fs::read(run.join("student.safetensors")).unwrap();
    let saved_st = SafeTensors::deserialize(&saved_bytes).unwrap();
    let counter = saved_st
        .tensor("_backbone.image_encoder.layer2.0.bn1.num_batches_tracked")
        .unwrap();
    assert_eq!(i64::from_le_bytes(counter.data().try_into().unwrap()), 11);
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    assert_eq!(
        (
            log.lines().count(),
            line["step"].as_u64(),
            line["epoch"].as_u64()
        ),
        (1, Some(1), Some(4))
    );
    assert!(run.join("loss.png").is_file());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_resumed_run_writes_the_bytes_of_the_uninterrupted_one_and_a_diverging_run_stops() {
    let root = scratch("train-cli-resume");
    let data = data_folder(&root);
    let bytes = fixture();
    let student = root.join("student.safetensors");
    weights_file(&bytes, "param", &student);
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let (straight, resumed) = (root.join("straight"), root.join("resumed"));
    let common_args = |run: &Path, steps: &str| -> Vec<String> {
        [
            "--data",
            &s(&data),
            "--student",
            &s(&student),
            "--out",
            &s(run),
            "--steps",
            steps,
            "--checkpoint-every",
            "1",
            "--seed",
            "5",
        ]
        .iter()
        .map(|a| a.to_string())
        .collect()
    };
    let run_train = |args: Vec<String>| {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = train(&refs);
        assert!(o.status.success(), "{}", text(&o.stderr));
    };
    run_train(common_args(&straight, "2"));
    run_train(common_args(&resumed, "1"));
    let mut again = common_args(&resumed, "2");
    again.extend(["--resume".to_string(), s(&resumed)]);
    run_train(again);
    for file in [
        "student.safetensors",
        "teacher.safetensors",
        "checkpoints/step-000000002/optimizer.safetensors",
    ] {
        assert!(
            std::fs::read(straight.join(file)).unwrap()
                == std::fs::read(resumed.join(file)).unwrap(),
            "{file} differs between the resumed and the uninterrupted run"
        );
    }
    let log = std::fs::read_to_string(resumed.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2, "{log}");
    // A new run into a run folder is refused; so is resuming with other settings.
    let o = train(
        &common_args(&straight, "3")
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(
        !o.status.success() && text(&o.stderr).contains("already holds a run"),
        "{}",
        text(&o.stderr)
    );
    let mut other = common_args(&straight, "3");
    other.extend([
        "--resume".into(),
        s(&straight),
        "--lr".into(),
        "1e-3".into(),
    ]);
    let o = train(&other.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        !o.status.success() && text(&o.stderr).contains("has lr"),
        "{}",
        text(&o.stderr)
    );

    // An absurd learning rate overflows the model by the next steps: the run stops, naming the
    // loss, and the last saved checkpoint is the current one.
    let diverging = root.join("diverging");
    let mut args = common_args(&diverging, "6");
    args.extend(["--lr".into(), "1e30".into()]);
    let o = train(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let err = text(&o.stderr);
    assert!(!o.status.success() && err.contains("the loss is"), "{err}");
    let pointer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(diverging.join("checkpoint.json")).unwrap())
            .unwrap();
    let step = pointer["step"].as_u64().unwrap();
    assert!(
        err.contains(&format!("last checkpoint (step {step})")),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
