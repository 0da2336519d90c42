//! Choosing an adapter and negotiating features and limits with it.

use crate::error::{Error, Result};

/// Which graphics API to run on.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub enum BackendChoice {
    /// `WGPU_BACKEND` if set, otherwise every backend wgpu was built with.
    #[default]
    Auto,
    /// Vulkan (Linux, Windows, Android; lavapipe).
    Vulkan,
    /// Metal (macOS, iOS).
    Metal,
    /// Direct3D 12 (Windows).
    Dx12,
    /// OpenGL / GLES.
    Gl,
}

impl std::str::FromStr for BackendChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "auto" => Self::Auto,
            "vulkan" | "vk" => Self::Vulkan,
            "metal" | "mtl" => Self::Metal,
            "dx12" | "d3d12" => Self::Dx12,
            "gl" | "gles" | "opengl" => Self::Gl,
            other => {
                return Err(Error::UnknownName {
                    what: "backend",
                    value: other.to_string(),
                    expected: "auto, vulkan, metal, dx12 or gl",
                })
            }
        })
    }
}

impl BackendChoice {
    /// The backends to look on: a `WGPU_BACKEND` that names none is an error, not an empty
    /// search.
    pub fn checked_backends(self) -> Result<wgpu::Backends> {
        let backends = self.backends();
        if backends.is_empty() {
            let var = std::env::var("WGPU_BACKEND").unwrap_or_default();
            return Err(Error::NoAdapter(format!(
                "WGPU_BACKEND='{var}' names no backend; use vulkan, metal, dx12 or gl (comma-separated), or unset it"
            )));
        }
        Ok(backends)
    }

    /// Empty when `WGPU_BACKEND` names none ([`BackendChoice::checked_backends`] says so).
    pub fn backends(self) -> wgpu::Backends {
        match self {
            Self::Auto => wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all()),
            Self::Vulkan => wgpu::Backends::VULKAN,
            Self::Metal => wgpu::Backends::METAL,
            Self::Dx12 => wgpu::Backends::DX12,
            Self::Gl => wgpu::Backends::GL,
        }
    }
}

/// How to pick the adapter in [`crate::Engine::new`].
#[derive(Clone, Debug, Default)]
pub struct EngineOptions {
    /// The graphics API.
    pub backend: BackendChoice,
    /// Case-insensitive substring of the adapter name; `WGPU_ADAPTER_NAME` when `None`.
    pub adapter_name: Option<String>,
    /// Folder for the persisted pipeline cache (see [`crate::gpu::default_cache_dir`]); `None`
    /// keeps nothing on disk.
    pub pipeline_cache_dir: Option<std::path::PathBuf>,
    /// Tune the kernels for this adapter class instead of the adapter's own (e.g. the GPU
    /// kernels on lavapipe, to test them); `None` takes the adapter's.
    pub tuning: Option<crate::gpu::tuning::AdapterClass>,
    /// Whether tile choices are measured on the adapter and kept in `pipeline_cache_dir`
    /// (see [`crate::gpu::autotune`]); off by default.
    pub autotune: crate::gpu::AutotuneMode,
}

#[cfg(not(target_arch = "wasm32"))]
/// Ranks device types: discrete > integrated > virtual > other > software. Among equals the
/// native APIs come before GL, whose compute path is the most restricted.
fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let ty = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let api = u8::from(info.backend == wgpu::Backend::Gl);
    (ty, api)
}

pub(crate) fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

#[cfg(not(target_arch = "wasm32"))]
pub(crate) fn choose_adapter(
    instance: &wgpu::Instance,
    opts: &EngineOptions,
) -> Result<wgpu::Adapter> {
    opts.backend.checked_backends()?;
    let mut adapters = pollster::block_on(instance.enumerate_adapters(opts.backend.backends()));
    if adapters.is_empty() {
        return Err(Error::NoAdapter(format!(
            "no adapter on backends {:?}; install a Vulkan/Metal/DX12 driver, or lavapipe \
             (`apt-get install mesa-vulkan-drivers` on Debian/Ubuntu)",
            opts.backend.backends()
        )));
    }
    let wanted = opts
        .adapter_name
        .clone()
        .or_else(|| std::env::var("WGPU_ADAPTER_NAME").ok())
        .filter(|s| !s.is_empty());
    if let Some(wanted) = wanted {
        let needle = wanted.to_lowercase();
        let names: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        adapters.retain(|a| a.get_info().name.to_lowercase().contains(&needle));
        if adapters.is_empty() {
            return Err(Error::NoAdapter(format!(
                "no adapter name contains '{wanted}'; found: {}",
                names.join("; ")
            )));
        }
    }
    adapters.sort_by_key(|a| rank(&a.get_info()));
    Ok(adapters.swap_remove(0))
}

/// Optional features we use when present; nothing here is required.
pub(crate) const OPTIONAL_FEATURES: wgpu::Features = wgpu::Features::SHADER_F16
    .union(wgpu::Features::SUBGROUP)
    .union(wgpu::Features::TIMESTAMP_QUERY)
    .union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS)
    .union(wgpu::Features::PIPELINE_CACHE);

/// The limits the kernels need. Buffer sizes are raised to what the adapter offers (large frames
/// and batches need them); everything else is the WebGPU default, which every kernel respects.
pub(crate) fn required_limits(
    adapter_name: &str,
    available: &wgpu::Limits,
) -> Result<wgpu::Limits> {
    let mut needed = wgpu::Limits {
        max_storage_buffers_per_shader_stage: 8,
        max_compute_workgroup_storage_size: WORKGROUP_STORAGE_BYTES,
        max_compute_invocations_per_workgroup: 256,
        ..wgpu::Limits::downlevel_defaults().using_resolution(available.clone())
    };
    needed.max_storage_buffer_binding_size = available.max_storage_buffer_binding_size;
    needed.max_buffer_size = available.max_buffer_size;
    // Texture mirrors are 1024 texels wide and as tall as the tensor needs (a 128 MiB binding
    // takes 8192 rows).
    needed.max_texture_dimension_2d = available.max_texture_dimension_2d;
    check_limits(adapter_name, &needed, available)?;
    Ok(needed)
}

pub(crate) fn check_limits(name: &str, needed: &wgpu::Limits, have: &wgpu::Limits) -> Result<()> {
    let pairs: [(&'static str, u64, u64); 7] = [
        (
            "max_storage_buffers_per_shader_stage",
            needed.max_storage_buffers_per_shader_stage.into(),
            have.max_storage_buffers_per_shader_stage.into(),
        ),
        (
            "max_compute_workgroup_storage_size",
            needed.max_compute_workgroup_storage_size.into(),
            have.max_compute_workgroup_storage_size.into(),
        ),
        (
            "max_compute_invocations_per_workgroup",
            needed.max_compute_invocations_per_workgroup.into(),
            have.max_compute_invocations_per_workgroup.into(),
        ),
        (
            "max_compute_workgroup_size_x",
            needed.max_compute_workgroup_size_x.into(),
            have.max_compute_workgroup_size_x.into(),
        ),
        (
            "max_compute_workgroups_per_dimension",
            needed.max_compute_workgroups_per_dimension.into(),
            have.max_compute_workgroups_per_dimension.into(),
        ),
        (
            "max_uniform_buffer_binding_size",
            needed.max_uniform_buffer_binding_size,
            have.max_uniform_buffer_binding_size,
        ),
        (
            "max_storage_buffer_binding_size",
            MIN_STORAGE_BINDING,
            have.max_storage_buffer_binding_size,
        ),
    ];
    for (limit, needed, available) in pairs {
        if available < needed {
            return Err(Error::LimitTooLow {
                adapter: name.to_string(),
                limit,
                needed,
                available,
            });
        }
    }
    Ok(())
}

/// Below this a full-size frame's largest activation (the stem output, 64 MiB) cannot be bound.
const MIN_STORAGE_BINDING: u64 = 64 << 20;

/// Workgroup memory every kernel stays within: the smallest value Metal devices report, which is
/// also below WebGPU's 16 KiB default and lavapipe's 32 KiB.
pub const WORKGROUP_STORAGE_BYTES: u32 = 16352;
