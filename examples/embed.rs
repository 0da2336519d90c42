//! A headless wgpu application with the planner inside it: its own instance, adapter and
//! device; a frame folder's three front cameras uploaded into textures as a renderer holds
//! them (`rgba8unorm-srgb`); its own work (a render pass) and the planner recorded into one
//! encoder; one submit; the plan awaited, and also copied on the GPU into the application's
//! own buffer. Prints the JSON line `dsup-wgpu infer` writes for that frame.
//!
//! ```sh
//! cargo run --release --example embed -- examples/frames/0001
//! cargo run --release --example embed -- FRAME_DIR --weights model.safetensors
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context};
use dsup_wgpu::io::frames::{frame_id, load_frame, FrameEntry};
use dsup_wgpu::io::output::{record, Format, FrameResult};
use dsup_wgpu::{
    CameraTextures, Engine, FrameImages, PlanLayout, Planner, PlannerOptions, RgbImage,
    TextureFrame,
};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args_os().skip(1);
    let mut dir = None;
    let mut weights = PathBuf::from("weights/demo.safetensors");
    while let Some(a) = args.next() {
        if a == "--weights" {
            weights = args.next().context("--weights needs a file")?.into();
        } else if dir.is_none() {
            dir = Some(PathBuf::from(a));
        } else {
            bail!("usage: embed FRAME_DIR [--weights FILE]");
        }
    }
    let dir = dir.context("usage: embed FRAME_DIR [--weights FILE]")?;

    // llvmpipe's vector width is fixed when the first instance loads the driver: 512 bits on
    // AMD CPUs with AVX-512, as `infer` runs (a no-op anywhere else, or once the variable is set).
    dsup_wgpu::gpu::choose_software_vectors();
    // The application's device, as any wgpu app makes it.
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::PRIMARY,
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let adapter = pollster::block_on(instance.request_adapter(&Default::default()))?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("embedding app"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;
    let engine = Engine::from_device(device.clone(), queue.clone(), adapter.get_info())?;
    let planner = Planner::load(&engine, &weights, &PlannerOptions::default())?;

    // The cameras, decoded as `infer` decodes them, in textures the application owns.
    let entry = FrameEntry {
        id: frame_id(dir.file_name().context("the frame folder has no name")?),
        dir: dir.clone(),
    };
    let frame = load_frame(&entry, None)?;
    let FrameImages::Cameras { left, front, right } = &frame.images else {
        bail!("{}: expected three cameras", dir.display());
    };
    let textures = [left, front, right].map(|img| camera_texture(&device, &queue, img));

    // The application's own work, then the planner, in one encoder and one submit.
    let viewport = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("viewport"),
        size: wgpu::Extent3d {
            width: 64,
            height: 64,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba8Unorm,
        usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
        view_formats: &[],
    });
    let layout: PlanLayout = planner.plan_layout();
    let path_on_gpu = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("the app's copy of the plan"),
        size: (layout.stride * 4) as u64,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut encoder = device.create_command_encoder(&Default::default());
    {
        let view = viewport.create_view(&Default::default());
        let _pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("the app's frame"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: &view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                    store: wgpu::StoreOp::Store,
                },
            })],
            ..Default::default()
        });
    }
    let recorded = planner.record(
        &mut encoder,
        &[TextureFrame {
            images: CameraTextures::Cameras([&textures[0], &textures[1], &textures[2]]),
            status: frame.status,
        }],
    )?;
    // The plan stays on the GPU too: a renderer would bind this to draw the path.
    encoder.copy_buffer_to_buffer(
        planner.plans_buffer()?,
        0,
        &path_on_gpu,
        0,
        path_on_gpu.size(),
    );
    queue.submit([encoder.finish()]);

    // A real app renders its next frames meanwhile; the plan is read when the GPU is done.
    let mut pending = recorded.submitted();
    let plan = loop {
        if let Some(plans) = pending.try_plans() {
            break plans?.into_iter().next().context("no plan")?;
        }
        device.poll(wgpu::PollType::wait_indefinitely())?;
    };
    print!(
        "{}",
        record(&FrameResult::new(entry.id, Ok(plan)), Format::Jsonl, false)
    );
    Ok(())
}

/// An `rgba8unorm-srgb` texture holding `img`'s bytes, as a renderer or decoder would.
fn camera_texture(device: &wgpu::Device, queue: &wgpu::Queue, img: &RgbImage) -> wgpu::Texture {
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
        format: wgpu::TextureFormat::Rgba8UnormSrgb,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    let rgba: Vec<u8> = img
        .data
        .chunks(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect();
    queue.write_texture(
        texture.as_image_copy(),
        &rgba,
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(4 * size.width),
            rows_per_image: Some(size.height),
        },
        size,
    );
    texture
}
