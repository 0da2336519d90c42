//! `dsup-wgpu info`: the adapters, and with --weights the model and the GPU memory it needs.

use std::time::Instant;

use clap::Args;
use dsup_wgpu::model::Planner;
use dsup_wgpu::BackendChoice;

use super::args::{DeviceArgs, ModelArgs};

#[derive(Args)]
pub struct InfoArgs {
    /// The model is described when --weights is given, planned with the other model options.
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn run(a: InfoArgs) -> anyhow::Result<()> {
    let backends = BackendChoice::from(a.device.backend).checked_backends()?;
    // The adapters listed are the ones `infer` would see, at the width it would run.
    let vectors = dsup_wgpu::gpu::choose_software_vectors();
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(backends));
    println!("adapters:");
    if adapters.is_empty() {
        println!("  none (install a Vulkan/Metal/DX12 driver, or lavapipe: apt-get install mesa-vulkan-drivers)");
    }
    for ad in &adapters {
        let i = ad.get_info();
        let l = ad.limits();
        let f = ad.features();
        let has = |x: wgpu::Features, n: &str| {
            if f.contains(x) {
                n.to_string()
            } else {
                format!("no {n}")
            }
        };
        println!(
            "  {} [{:?}, {:?}] driver {} {}\n    max storage binding {} MiB, max buffer {} MiB, workgroup memory {} KiB; {}, {}, {}",
            i.name,
            i.backend,
            i.device_type,
            i.driver,
            i.driver_info,
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20,
            l.max_compute_workgroup_storage_size >> 10,
            has(wgpu::Features::SHADER_F16, "f16"),
            has(wgpu::Features::SUBGROUP, "subgroups"),
            has(wgpu::Features::TIMESTAMP_QUERY, "timestamps"),
        );
        if i.name.contains("llvmpipe") {
            println!("    vector width: {vectors}");
        }
    }
    if a.model.weights.is_none() {
        return Ok(());
    }
    let weights = a.model.weights_path();
    let engine = a.device.engine()?;
    println!("chosen: {}", engine.adapter_description());
    println!("tuning: {}", engine.tuning());
    let t0 = Instant::now();
    let planner = a.model.load(&engine)?;
    let c = planner.config();
    println!(
        "model {} (loaded in {:.1} s):",
        weights.display(),
        t0.elapsed().as_secs_f64()
    );
    println!("  backbone {}", planner.backbone_summary());
    println!(
        "  input {}x{}, anchors {}x{} ({} tokens), d_model {}, ffn {}, heads {}, decoder {} + refinement {} layers",
        c.image_width, c.image_height, c.anchor_rows, c.anchor_cols, c.tokens(), c.d_model, c.d_ffn, c.heads,
        c.decoder_layers, c.refinement_layers
    );
    println!(
        "  vocabulary {} x {} poses, top-{}, scores: {}",
        c.vocab_size,
        c.poses,
        c.top_k,
        if c.stable_scores {
            "stable log forms"
        } else {
            "official two-step fp32 logs"
        }
    );
    println!(
        "  parameters {:.2}M",
        planner.parameter_count() as f64 / 1e6
    );
    println!(
        "  GPU memory of the plan (batch {}, {} weights): {:.1} MiB",
        planner.batch(),
        a.model.precision_name(),
        planner.gpu_bytes() as f64 / (1 << 20) as f64
    );
    println!("  {}", intermediates_line(&planner));
    println!("  dispatches per batch: {}", planner.dispatch_count());
    Ok(())
}

pub fn intermediates_line(planner: &Planner) -> String {
    let (separate, shared) = planner.intermediate_bytes();
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    format!(
        "intermediate buffers: {:.1} MiB, shared by liveness ({:.1} MiB if each had its own; texture mirrors extra)",
        mib(shared),
        mib(separate)
    )
}
