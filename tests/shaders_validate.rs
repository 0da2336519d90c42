//! Every shader parses and validates with naga, and stays inside the portable workgroup limits.
//! Needs no GPU.

use dsup_wgpu::gpu::shader::{specialise, Spec};
use dsup_wgpu::gpu::WORKGROUP_STORAGE_BYTES;
use dsup_wgpu::kernels::SHADERS;

fn validate(name: &str, source: &str) {
    let module = naga::front::wgsl::parse_str(source)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(source)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(source)));
    drop(info);

    let mut workgroup_bytes = 0u32;
    for (_, var) in module.global_variables.iter() {
        if var.space == naga::AddressSpace::WorkGroup {
            workgroup_bytes += module.types[var.ty].inner.size(module.to_ctx());
        }
    }
    assert!(
        workgroup_bytes <= WORKGROUP_STORAGE_BYTES,
        "{name}: {workgroup_bytes} bytes of workgroup memory, limit {WORKGROUP_STORAGE_BYTES}"
    );
    for ep in &module.entry_points {
        let invocations: u32 = ep.workgroup_size.iter().product();
        assert!(
            invocations <= 256,
            "{name}::{}: {invocations} invocations per workgroup, limit 256",
            ep.name
        );
    }
}

#[test]
fn every_shader_file_validates_with_its_defaults() {
    assert!(SHADERS.len() >= 10);
    for (name, source) in SHADERS {
        let expanded =
            specialise(name, source, &Spec::new()).expect("unroll blocks are well formed");
        validate(name, &expanded);
    }
}

#[test]
fn specialised_variants_validate() {
    let tiles = [
        (1u32, 4u32, 8u32, 8u32),
        (8, 4, 8, 4),
        (4, 8, 16, 8),
        (16, 16, 8, 4),
    ];
    for (name, source) in SHADERS {
        // The texture kernels count their tile width in vec4 columns.
        let width = match *name {
            "matmul.wgsl" | "matmul_scalar.wgsl" => "TN",
            "matmul_tex.wgsl" | "conv2d.wgsl" => "TN4",
            _ => continue,
        };
        for (tm, tn, wx, wy) in tiles {
            let tn = if width == "TN4" { tn.div_ceil(4) } else { tn };
            let spec = Spec::new()
                .with("TM", tm)
                .with(width, tn)
                .with("WG_X", wx)
                .with("WG_Y", wy);
            let text = specialise(name, source, &spec).expect("spec constants exist");
            validate(&format!("{name}[{tm}x{tn},{wx}x{wy}]"), &text);
        }
    }
    for (name, source) in SHADERS {
        if *name != "attention.wgsl" {
            continue;
        }
        for (tq, tk) in [(1u32, 4u32), (2, 8), (8, 16)] {
            let spec = Spec::new().with("TQ", tq).with("TK", tk);
            validate(
                &format!("{name}[{tq}x{tk}]"),
                &specialise(name, source, &spec).expect("spec constants exist"),
            );
        }
    }
}

#[test]
fn a_broken_shader_is_rejected() {
    // Guards the validator itself: the checks above must be able to fail.
    let result = std::panic::catch_unwind(|| validate("broken", "fn main( { }"));
    assert!(result.is_err());
    let oversized = "var<workgroup> big: array<f32, 8192>;\n@compute @workgroup_size(64) fn main() { big[0] = 1.0; }";
    assert!(std::panic::catch_unwind(|| validate("oversized", oversized)).is_err());
}
