//! The planner inside an application: camera textures in (bit-identical to the upload path),
//! recording into the application's encoder, plans read back asynchronously or used on the
//! GPU, concurrent use, typed errors, and the embedding example against `infer`.

mod common;

use std::sync::OnceLock;

use common::cli::{dsup, root, scores_agree, text};
use dsup_wgpu::io::frames::{frame_id, load_frame, load_panorama, FrameEntry};
use dsup_wgpu::model::Intermediate;
use dsup_wgpu::{
    CameraTextures, Engine, Error, Frame, FrameImages, Plan, Planner, PlannerOptions, RgbImage,
    TextureFrame,
};

/// An engine on a device this test created itself, as an application does.
fn app_engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| app_device().expect("a wgpu adapter (install lavapipe)"))
}

fn app_device() -> Result<Engine, Box<dyn std::error::Error>> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::PRIMARY,
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let adapter = pollster::block_on(instance.request_adapter(&Default::default()))?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;
    Ok(Engine::from_device(device, queue, adapter.get_info())?)
}

/// An engine and a second device on the same adapter.
fn two_devices() -> Result<(Engine, wgpu::Device, wgpu::Queue), Box<dyn std::error::Error>> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::PRIMARY,
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let adapter = pollster::block_on(instance.request_adapter(&Default::default()))?;
    let desc = wgpu::DeviceDescriptor {
        required_limits: adapter.limits(),
        ..Default::default()
    };
    let (device, queue) = pollster::block_on(adapter.request_device(&desc))?;
    let (other, other_queue) = pollster::block_on(adapter.request_device(&desc))?;
    let engine = Engine::from_device(device, queue, adapter.get_info())?;
    Ok((engine, other, other_queue))
}

fn planner(engine: &Engine, batch: usize) -> Planner {
    let opts = PlannerOptions {
        batch,
        ..Default::default()
    };
    Planner::load(engine, &root().join("weights/demo.safetensors"), &opts).unwrap()
}

fn entry(id: &str) -> FrameEntry {
    let dir = root().join("examples/frames").join(id);
    FrameEntry {
        id: frame_id(dir.file_name().unwrap()),
        dir,
    }
}

fn demo_frames() -> Vec<Frame> {
    ["0001", "0002", "0003"]
        .iter()
        .map(|id| load_frame(&entry(id), None).unwrap())
        .collect()
}

fn texture(e: &Engine, img: &RgbImage, format: wgpu::TextureFormat) -> wgpu::Texture {
    texture_with(
        e.device(),
        e.queue(),
        img,
        format,
        wgpu::TextureUsages::TEXTURE_BINDING,
    )
}

fn texture_with(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    img: &RgbImage,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
) -> wgpu::Texture {
    let size = wgpu::Extent3d {
        width: img.width as u32,
        height: img.height as u32,
        depth_or_array_layers: 1,
    };
    let texture = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("camera"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage: usage | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    let bgra = matches!(
        format,
        wgpu::TextureFormat::Bgra8Unorm | wgpu::TextureFormat::Bgra8UnormSrgb
    );
    let texels: Vec<u8> = img
        .data
        .chunks(3)
        .flat_map(|p| {
            if bgra {
                [p[2], p[1], p[0], 255]
            } else {
                [p[0], p[1], p[2], 255]
            }
        })
        .collect();
    queue.write_texture(
        texture.as_image_copy(),
        &texels,
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(4 * size.width),
            rows_per_image: Some(size.height),
        },
        size,
    );
    texture
}

/// The textures of a host frame, all in `format`.
fn textures_of(e: &Engine, frame: &Frame, format: wgpu::TextureFormat) -> Vec<wgpu::Texture> {
    frame
        .images
        .images()
        .iter()
        .map(|img| texture(e, img, format))
        .collect()
}

fn as_images<'a>(frame: &Frame, t: &'a [wgpu::Texture]) -> CameraTextures<'a> {
    match &frame.images {
        FrameImages::Cameras { .. } => CameraTextures::Cameras([&t[0], &t[1], &t[2]]),
        FrameImages::Stitched(_) => CameraTextures::Stitched(&t[0]),
        FrameImages::Panorama { angle_deg, .. } => CameraTextures::Panorama {
            cameras: [&t[0], &t[1], &t[2], &t[3], &t[4]],
            angle_deg: *angle_deg,
        },
    }
}

fn input_bits(p: &Planner, frames: usize) -> Vec<u32> {
    let input = p.read_intermediate(Intermediate::Input).unwrap();
    let per = input.len() / p.batch();
    input[..frames * per].iter().map(|v| v.to_bits()).collect()
}

/// A stitched view at the model's size holding every byte value in every channel.
fn every_byte_image(size: dsup_wgpu::Size) -> RgbImage {
    let data = (0..size.pixels() * 3)
        .map(|i| ((i * 7 + i / 3 * 13) % 256) as u8)
        .collect();
    RgbImage::new(size.width, size.height, data).unwrap()
}

#[test]
fn textures_give_the_upload_path_bit_for_bit() {
    let e = app_engine();
    assert!(
        e.is_software() == common::engine().is_software(),
        "an app's device knows its adapter kind"
    );
    let p = planner(e, 1);
    let model = p.config().image_size();
    let mut cases: Vec<(Frame, wgpu::TextureFormat)> = demo_frames()
        .into_iter()
        .zip([
            wgpu::TextureFormat::Rgba8Unorm,
            wgpu::TextureFormat::Rgba8UnormSrgb,
            wgpu::TextureFormat::Bgra8Unorm,
        ])
        .collect();
    let status = cases[0].0.status;
    cases.push((
        Frame {
            images: FrameImages::Stitched(every_byte_image(model)),
            status,
        },
        wgpu::TextureFormat::Bgra8UnormSrgb,
    ));
    for angle in [-17.5, 30.0] {
        cases.push((
            load_panorama(&entry("0001"), angle).unwrap(),
            wgpu::TextureFormat::Rgba8UnormSrgb,
        ));
    }
    for (frame, format) in &cases {
        let what = format!("{:?} from {format:?}", frame.images.kind());
        let uploaded = p.plan(std::slice::from_ref(frame)).unwrap();
        let want = input_bits(&p, 1);
        let t = textures_of(e, frame, *format);
        let from_textures = p
            .plan_textures(&[TextureFrame {
                images: as_images(frame, &t),
                status: frame.status,
            }])
            .unwrap();
        let got = input_bits(&p, 1);
        let differing = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "{what}: backbone input floats differ");
        assert_eq!(from_textures, uploaded, "{what}: plans differ");
    }
}

/// Records `frames` (one batch) into a new encoder of the planner's device.
fn record_batch<'p>(
    p: &'p Planner,
    frames: &[TextureFrame<'_>],
) -> (wgpu::CommandEncoder, dsup_wgpu::RecordedPlans<'p>) {
    let mut encoder = p
        .engine()
        .device()
        .create_command_encoder(&Default::default());
    let recorded = p.record(&mut encoder, frames).unwrap();
    (encoder, recorded)
}

#[test]
fn batches_recorded_into_app_encoders_plan_in_any_submit_order() {
    let e = app_engine();
    let p = planner(e, 2);
    let frames = demo_frames();
    let want = p.plan(&frames).unwrap();
    let textures: Vec<Vec<wgpu::Texture>> = frames
        .iter()
        .map(|f| textures_of(e, f, wgpu::TextureFormat::Rgba8UnormSrgb))
        .collect();
    let tf: Vec<TextureFrame> = frames
        .iter()
        .zip(&textures)
        .map(|(f, t)| TextureFrame {
            images: as_images(f, t),
            status: f.status,
        })
        .collect();
    // Two batches recorded before either is submitted, submitted in reverse order.
    let (first_encoder, first) = record_batch(&p, &tf[..2]);
    let (second_encoder, second) = record_batch(&p, &tf[2..]);
    let third = p.record(
        &mut e.device().create_command_encoder(&Default::default()),
        &tf[..1],
    );
    assert!(third.is_err(), "a third batch in flight");
    e.queue().submit([second_encoder.finish()]);
    let second = second.submitted();
    e.queue().submit([first_encoder.finish()]);
    let first = first.submitted();
    // The plans arrive through the map callback: a future woken by another thread's polling.
    let device = e.device().clone();
    let poller = std::thread::spawn(move || {
        for _ in 0..2 {
            let _ = device.poll(wgpu::PollType::wait_indefinitely());
        }
    });
    let first: Vec<Plan> = pollster::block_on(first).unwrap();
    poller.join().unwrap();
    let mut second = second;
    let second = loop {
        if let Some(plans) = second.try_plans() {
            break plans.unwrap();
        }
        let _ = e.device().poll(wgpu::PollType::wait_indefinitely());
    };
    assert_eq!([first, second].concat(), want);

    // The plans on the GPU are the plans read back.
    let (encoder, recorded) = record_batch(&p, &tf[..2]);
    e.queue().submit([encoder.finish()]);
    let plans = recorded.submitted().wait().unwrap();
    let layout = p.plan_layout();
    let bytes = e
        .read_bytes(p.plans_buffer().unwrap(), 0, layout.bytes())
        .unwrap();
    let words: Vec<u32> = bytemuck::pod_collect_to_vec(&bytes);
    assert_eq!(layout.parse(&words, 2).unwrap(), plans);
    assert_eq!(plans, want[..2]);
    let record = &words[layout.stride..];
    assert_eq!(record[0] as usize, plans[1].vocab_index);
    assert_eq!(f32::from_bits(record[1]), plans[1].score);
}

#[test]
fn two_threads_planning_at_once_get_the_sequential_plans() {
    let e = app_engine();
    let p = planner(e, 1);
    let frames = demo_frames();
    let want: Vec<Plan> = frames
        .iter()
        .map(|f| p.plan(std::slice::from_ref(f)).unwrap().remove(0))
        .collect();
    let textures: Vec<Vec<wgpu::Texture>> = frames
        .iter()
        .map(|f| textures_of(e, f, wgpu::TextureFormat::Rgba8Unorm))
        .collect();
    std::thread::scope(|s| {
        let host = s.spawn(|| {
            (0..4)
                .map(|i| p.plan(&frames[i % 3..i % 3 + 1]).unwrap().remove(0))
                .collect::<Vec<_>>()
        });
        let gpu = s.spawn(|| {
            (0..4)
                .map(|i| {
                    let j = (i + 1) % 3;
                    let tf = TextureFrame {
                        images: as_images(&frames[j], &textures[j]),
                        status: frames[j].status,
                    };
                    p.plan_textures(&[tf]).unwrap().remove(0)
                })
                .collect::<Vec<_>>()
        });
        for (i, plan) in host.join().unwrap().iter().enumerate() {
            assert_eq!(plan, &want[i % 3], "host thread, run {i}");
        }
        for (i, plan) in gpu.join().unwrap().iter().enumerate() {
            assert_eq!(plan, &want[(i + 1) % 3], "texture thread, run {i}");
        }
    });
}

#[test]
fn bad_textures_and_buffers_are_typed_errors() {
    let e = app_engine();
    let p = planner(e, 1);
    let frame = &demo_frames()[0];
    let status = frame.status;
    let good = textures_of(e, frame, wgpu::TextureFormat::Rgba8Unorm);
    let small = texture(
        e,
        &RgbImage::new(640, 360, vec![0; 640 * 360 * 3]).unwrap(),
        wgpu::TextureFormat::Rgba8Unorm,
    );
    let plan_with = |images: CameraTextures| {
        let mut encoder = e.device().create_command_encoder(&Default::default());
        let result = p
            .record(&mut encoder, &[TextureFrame { images, status }])
            .map(|_| ());
        // A refused batch leaves the application's encoder valid.
        e.checked("the app's submit", || e.queue().submit([encoder.finish()]))
            .unwrap();
        result
    };
    let err = plan_with(CameraTextures::Cameras([&good[0], &small, &good[2]])).unwrap_err();
    assert!(
        err.to_string().contains("CAM_F0") && err.to_string().contains("640x360"),
        "{err}"
    );
    let float = e.device().create_texture(&wgpu::TextureDescriptor {
        label: None,
        size: good[0].size(),
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba16Float,
        usage: wgpu::TextureUsages::TEXTURE_BINDING,
        view_formats: &[],
    });
    let err = plan_with(CameraTextures::Cameras([&float, &good[1], &good[2]])).unwrap_err();
    assert!(err.to_string().contains("Rgba16Float"), "{err}");
    let copy_only = texture_with(
        e.device(),
        e.queue(),
        frame.images.images()[2],
        wgpu::TextureFormat::Rgba8Unorm,
        wgpu::TextureUsages::empty(),
    );
    let err = plan_with(CameraTextures::Cameras([&good[0], &good[1], &copy_only])).unwrap_err();
    assert!(err.to_string().contains("TEXTURE_BINDING"), "{err}");
    let err = plan_with(CameraTextures::Panorama {
        cameras: [&good[0], &good[1], &good[2], &good[0], &good[1]],
        angle_deg: 400.0,
    })
    .unwrap_err();
    assert!(err.to_string().contains("400"), "{err}");

    // A texture of another device (of the same instance, where wgpu can tell): wgpu's
    // validation error, caught, named, and nothing recorded.
    let (other, foreign_device, foreign_queue) = two_devices().unwrap();
    let p_other = planner(&other, 1);
    let mine = textures_of(&other, frame, wgpu::TextureFormat::Rgba8Unorm);
    let foreign = texture_with(
        &foreign_device,
        &foreign_queue,
        frame.images.images()[1],
        wgpu::TextureFormat::Rgba8Unorm,
        wgpu::TextureUsages::TEXTURE_BINDING,
    );
    let mut encoder = other.device().create_command_encoder(&Default::default());
    let images = CameraTextures::Cameras([&mine[0], &foreign, &mine[2]]);
    let err = p_other
        .record(&mut encoder, &[TextureFrame { images, status }])
        .map(|_| ())
        .unwrap_err();
    other
        .checked("the app's submit", || {
            other.queue().submit([encoder.finish()])
        })
        .unwrap();
    assert!(matches!(err, Error::Gpu { .. }), "{err:?}");
    assert!(err.to_string().contains("camera textures"), "{err}");

    // Still planning after all of that.
    let plans = plan_with(CameraTextures::Cameras([&good[0], &good[1], &good[2]]));
    assert!(plans.is_ok());

    // A GPU input buffer the planner cannot copy from.
    let model = p.config().image_size();
    let shape = [1, model.height, model.width, 4];
    let bytes = (model.pixels() * 16) as u64;
    let storage_only = e.device().create_buffer(&wgpu::BufferDescriptor {
        label: Some("app input"),
        size: bytes,
        usage: wgpu::BufferUsages::STORAGE,
        mapped_at_creation: false,
    });
    let input = dsup_wgpu::GpuTensor::from_buffer(storage_only, &shape).unwrap();
    let err = p.plan_gpu_input(&input, &[status]).unwrap_err();
    assert!(err.to_string().contains("COPY_SRC"), "{err}");
    let mut encoder = e.device().create_command_encoder(&Default::default());
    assert!(p.record_gpu_input(&mut encoder, &input, &[status]).is_err());
    assert!(p.record(&mut encoder, &[]).is_err(), "an empty batch");
}

#[test]
fn the_embedding_example_prints_what_infer_prints() {
    let exe = std::env::current_exe().unwrap();
    let example = exe
        .parent()
        .and_then(|deps| deps.parent())
        .map(|profile| profile.join("examples").join("embed"))
        .unwrap();
    assert!(
        example.exists(),
        "{} (cargo test builds the examples)",
        example.display()
    );
    let o = std::process::Command::new(&example)
        .arg("examples/frames/0001")
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let infer = dsup(&["infer", "examples/frames"]);
    assert!(infer.status.success(), "stderr: {}", text(&infer.stderr));
    let line = text(&infer.stdout)
        .lines()
        .find(|l| l.contains("\"0001\""))
        .map(str::to_owned)
        .unwrap();
    // The same record, but for `made_by`: what made infer's run (for --resume), which an
    // application writing its own records has no use for.
    let mut want: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert!(want["made_by"].is_object(), "{line}");
    want.as_object_mut().unwrap().remove("made_by");
    let mut got: serde_json::Value = serde_json::from_str(text(&o.stdout).trim_end()).unwrap();
    // The app's device has none of the optional features (SUBGROUP among them), so its kernels
    // may sum in another order than infer's: with 16-lane subgroups (llvmpipe at 512 bits) the
    // attention's key blocks differ. The plan must be the same; the score to float rounding.
    let score = |v: &mut serde_json::Value| {
        v.as_object_mut()
            .and_then(|o| o.remove("score"))
            .and_then(|s| s.as_f64())
            .unwrap()
    };
    let (got_score, want_score) = (score(&mut got), score(&mut want));
    assert!(
        scores_agree(got_score, want_score),
        "score {got_score} against infer's {want_score}"
    );
    assert_eq!(got, want);
}

#[test]
fn the_planner_and_its_pending_plans_cross_threads() {
    fn send_sync<T: Send + Sync>() {}
    fn send<T: Send>() {}
    send_sync::<Planner>();
    send_sync::<Engine>();
    send::<dsup_wgpu::PendingPlans<'static>>();
    send::<dsup_wgpu::RecordedPlans<'static>>();
}

/// An application device with fewer storage textures per stage than a kernel's mirrors reads
/// them as sampled textures, with the same bits as the engine that reads them as storage
/// textures; and an engine's tuning cannot change once it has made a tensor.
#[test]
fn devices_without_storage_textures_read_mirrors_sampled() {
    use dsup_wgpu::kernels::matmul::{BLayout, Matmul, MatmulIo};
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::PRIMARY,
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let adapter = pollster::block_on(instance.request_adapter(&Default::default())).unwrap();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        required_limits: wgpu::Limits {
            max_storage_textures_per_shader_stage: 3,
            ..adapter.limits()
        },
        required_features: adapter.features(),
        ..Default::default()
    }))
    .unwrap();
    let few = Engine::from_device(device, queue, adapter.get_info()).unwrap();
    let full = app_engine();
    assert!(
        full.tuning().storage_mirrors,
        "{}",
        full.adapter_description()
    );
    assert!(!few.tuning().storage_mirrors);
    let (m, n, k) = (45, 36, 132);
    let a: Vec<f32> = (0..m * k)
        .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
        .collect();
    let b: Vec<f32> = (0..k * n)
        .map(|i| ((i * 53) % 97) as f32 / 48.0 - 1.0)
        .collect();
    let product = |e: &Engine| {
        let ta = e.upload_f32("a", &a, &[m * k]).unwrap();
        let tb = e.upload_f32("b", &b, &[k * n]).unwrap();
        let tc = e.tensor("c", &[m * n]).unwrap();
        let d = Matmul::new(m, n, k)
            .b_layout(BLayout::RowMajor)
            .build(e, MatmulIo::new(&ta, &tb, &tc))
            .unwrap();
        e.run(&[&d]).unwrap();
        (e.read_f32(&tc).unwrap(), d.variant().to_string())
    };
    let (sampled, variant) = product(&few);
    assert!(variant.starts_with("matmul_tex"), "{variant}");
    assert_eq!(sampled, product(full).0);
    let tuning = few.tuning();
    let err = few.with_tuning(tuning).err().map(|e| e.to_string());
    assert!(
        err.as_deref()
            .is_some_and(|e| e.contains("before any tensor or pipeline")),
        "{err:?}"
    );
}

#[test]
fn a_load_reports_its_steps_and_pipelines_while_it_runs() {
    use dsup_wgpu::gpu::LoadStep;
    use std::sync::atomic::{AtomicBool, Ordering};

    // A device of its own: no pipeline built before this load.
    let engine = app_device().expect("a wgpu adapter (install lavapipe)");
    assert_eq!(engine.load_progress().step, None);
    let done = AtomicBool::new(false);
    let (seen, planner) = std::thread::scope(|s| {
        let watcher = s.spawn(|| {
            let mut seen = Vec::new();
            let mut last = 0;
            while !done.load(Ordering::Relaxed) {
                let p = engine.load_progress();
                assert!(
                    p.pipelines >= last,
                    "pipelines went from {last} to {}",
                    p.pipelines
                );
                last = p.pipelines;
                if let Some(step) = p.step {
                    if seen.last().map(|&(s, _)| s) != Some(step) {
                        seen.push((step, p.pipelines));
                    }
                }
                std::thread::yield_now();
            }
            seen
        });
        let planner = planner(&engine, 1);
        done.store(true, Ordering::Relaxed);
        (watcher.join().unwrap(), planner)
    });
    let steps: Vec<LoadStep> = seen.iter().map(|&(s, _)| s).collect();
    assert!(
        steps.contains(&LoadStep::Pipelines),
        "the pipeline step was never seen: {seen:?}"
    );
    // Steps only move forward.
    let order = |s: &LoadStep| {
        [LoadStep::Weights, LoadStep::Tiles, LoadStep::Pipelines]
            .iter()
            .position(|x| x == s)
    };
    assert!(
        steps.windows(2).all(|w| order(&w[0]) < order(&w[1])),
        "{seen:?}"
    );
    let after = engine.load_progress();
    assert_eq!(after.step, None, "a finished load still reports a step");
    assert!(after.pipelines > 0 && after.pipelines == engine.pipeline_count());
    drop(planner);
}

#[test]
fn planners_loading_at_once_on_one_engine_share_their_pipelines() {
    // A fresh device: every pipeline is new, prepared by both loads and compiled by either
    // (a load compiles its pipelines together on several threads, after recording them).
    let engine = app_device().expect("a wgpu adapter (install lavapipe)");
    let frames = demo_frames();
    let plans: Vec<Vec<Plan>> = std::thread::scope(|s| {
        let loads: Vec<_> = (0..3)
            .map(|_| s.spawn(|| planner(&engine, 1).plan(&frames[..1]).unwrap()))
            .collect();
        loads.into_iter().map(|l| l.join().unwrap()).collect()
    });
    for p in &plans[1..] {
        assert_eq!(p[0].vocab_index, plans[0][0].vocab_index);
        assert_eq!(p[0].score.to_bits(), plans[0][0].score.to_bits());
    }
    let alone = planner(app_engine(), 1).plan(&frames[..1]).unwrap();
    assert_eq!(alone[0].vocab_index, plans[0][0].vocab_index);
}
