//! The device, its queue, and everything that is created once per device (its pipelines, in
//! `pipeline.rs`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::gpu::adapter;
#[cfg(not(target_arch = "wasm32"))]
use crate::gpu::adapter::EngineOptions;
use crate::gpu::autotune::{AutotuneMode, TuneTable};
use crate::gpu::pipeline::{Pipeline, PipelineKey};
use crate::gpu::pipeline_cache::DiskCache;
use crate::gpu::tuning::{AdapterClass, Tuning};
use crate::gpu::GpuTensor;

/// Owns (or borrows, via [`Engine::from_device`]) a wgpu device and caches every pipeline built
/// on it. Cloning is cheap: clones share the device and the cache.
#[derive(Clone)]
pub struct Engine {
    pub(super) inner: Arc<Inner>,
}

pub(super) struct Inner {
    pub(super) device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    tuning: Tuning,
    pub(super) pipelines: Mutex<HashMap<PipelineKey, Arc<Pipeline>>>,
    pool: crate::gpu::BufferPool,
    /// Bytes of every tensor buffer, texture mirror and staging buffer created so far.
    allocated: std::sync::atomic::AtomicU64,
    pub(super) disk_cache: Option<DiskCache>,
    /// Measured kernel choices (see [`crate::gpu::autotune`]); `None`: the built-in rules.
    autotune: Option<TuneTable>,
    unused: std::sync::OnceLock<GpuTensor>,
    discarded: std::sync::OnceLock<GpuTensor>,
    /// `$DSUP_DUMP_SHADERS`: where every expanded shader source is written before it compiles,
    /// so a compiler message's line number can be read against it.
    pub(super) dump_dir: Option<PathBuf>,
    load_step: super::progress::StepCell,
    /// Pipelines threads asked for under `defer_compiles` and not compiled yet, by thread.
    pub(super) deferred: Mutex<Vec<(std::thread::ThreadId, Arc<Pipeline>)>>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("adapter", &self.adapter_description())
            .finish()
    }
}

impl Engine {
    /// Picks an adapter (see [`EngineOptions`]) and creates a device on it. Blocks while the
    /// device is created: in a browser, use [`Engine::from_adapter`].
    ///
    /// Before the process's first instance this may set `LP_NATIVE_VECTOR_WIDTH=512` (llvmpipe's
    /// vector width, on AMD CPUs with AVX-512, where it is unset): see
    /// [`crate::gpu::choose_software_vectors`].
    #[cfg(not(target_arch = "wasm32"))]
    pub fn new(opts: &EngineOptions) -> Result<Self> {
        super::choose_software_vectors();
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = opts.backend.checked_backends()?;
        let instance = wgpu::Instance::new(desc);
        let adapter = adapter::choose_adapter(&instance, opts)?;
        let mut engine = pollster::block_on(Self::from_adapter(&adapter))?;
        let cache = opts
            .pipeline_cache_dir
            .as_deref()
            .and_then(|dir| DiskCache::open(engine.device(), &engine.inner.info, dir));
        if let Some(inner) = Arc::get_mut(&mut engine.inner) {
            inner.disk_cache = cache;
        }
        let engine = match opts.tuning {
            Some(class) => engine.tuned_for(class)?,
            None => engine,
        };
        match opts.autotune {
            AutotuneMode::Off => Ok(engine),
            mode => engine.with_autotune(mode, opts.pipeline_cache_dir.as_deref()),
        }
    }

    /// Creates a device on `adapter` with the limits the kernels need and the optional
    /// features it has. Never blocks: the one constructor a browser (WebGPU) can use.
    pub async fn from_adapter(adapter: &wgpu::Adapter) -> Result<Self> {
        let info = adapter.get_info();
        let name = adapter::describe(&info);
        let required_limits = adapter::required_limits(&name, &adapter.limits())?;
        let required_features = adapter.features() & adapter::OPTIONAL_FEATURES;
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("dsup-wgpu"),
                required_features,
                required_limits,
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await?;
        Ok(Self::wrap(device, queue, info))
    }

    /// Persists the driver's pipeline cache (when the engine was created with a cache folder
    /// and the backend supports one). Returns where it went and how many bytes.
    pub fn save_pipeline_cache(&self) -> Result<Option<(std::path::PathBuf, usize)>> {
        match &self.inner.disk_cache {
            Some(c) => c.save(),
            None => Ok(None),
        }
    }

    /// Runs on a device the application already owns, created from the adapter `info`
    /// describes (`adapter.get_info()`): the kernels' tile choices depend on the kind of
    /// adapter (a software rasteriser wants other tiles than a GPU). No instance or adapter is
    /// created; the device's own limits are checked against what the kernels need. The
    /// application keeps using its device and queue; the engine holds clones of them.
    pub fn from_device(
        device: wgpu::Device,
        queue: wgpu::Queue,
        info: wgpu::AdapterInfo,
    ) -> Result<Self> {
        let limits = device.limits();
        let needed = wgpu::Limits {
            max_storage_buffers_per_shader_stage: 8,
            max_compute_workgroup_storage_size: adapter::WORKGROUP_STORAGE_BYTES,
            max_compute_invocations_per_workgroup: 256,
            ..wgpu::Limits::downlevel_defaults()
        };
        let name = format!("application device on {}", adapter::describe(&info));
        adapter::check_limits(&name, &needed, &limits)?;
        Ok(Self::wrap(device, queue, info))
    }

    fn wrap(device: wgpu::Device, queue: wgpu::Queue, info: wgpu::AdapterInfo) -> Self {
        let tuning = device_tuning(AdapterClass::of(&info), &device, &info);
        Self {
            inner: Arc::new(Inner {
                device,
                queue,
                info,
                tuning,
                pipelines: Mutex::new(HashMap::new()),
                pool: Default::default(),
                allocated: Default::default(),
                disk_cache: None,
                autotune: None,
                unused: Default::default(),
                discarded: Default::default(),
                dump_dir: std::env::var_os("DSUP_DUMP_SHADERS")
                    .filter(|d| !d.is_empty())
                    .map(PathBuf::from),
                load_step: Default::default(),
                deferred: Default::default(),
            }),
        }
    }

    /// The device every tensor and pipeline of this engine lives on.
    pub fn device(&self) -> &wgpu::Device {
        &self.inner.device
    }

    /// The queue the engine submits to.
    pub fn queue(&self) -> &wgpu::Queue {
        &self.inner.queue
    }

    /// The adapter the device was created on.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.inner.info
    }

    /// The adapter's name, backend and kind, for reports.
    pub fn adapter_description(&self) -> String {
        adapter::describe(&self.inner.info)
    }

    /// Whether the adapter is a software rasteriser (lavapipe, WARP, SwiftShader).
    pub fn is_software(&self) -> bool {
        self.inner.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The engine with its kernels tuned for `class` instead of its adapter's (e.g. the GPU
    /// kernels on a software adapter, to test them), before anything is built on it: an
    /// engine that has been cloned cannot change its tuning.
    pub fn tuned_for(self, class: AdapterClass) -> Result<Self> {
        let tuning = device_tuning(class, self.device(), self.adapter_info());
        self.with_tuning(tuning)
    }

    /// The engine making exactly the choices of `tuning` (one of [`Engine::tuning`]'s with a
    /// field changed, e.g. sampled mirrors on llvmpipe to compare), before anything is built on
    /// it: no tensor, mirror or pipeline yet, since mirrors are made for the tuning's reads.
    /// Choices the device lacks the features or limits for fail when a kernel needs them.
    pub fn with_tuning(mut self, tuning: Tuning) -> Result<Self> {
        if self.bytes_allocated() != 0 || self.pipeline_count() != 0 {
            return Err(Error::Usage(
                "the engine's tuning can only change before any tensor or pipeline is made on it"
                    .into(),
            ));
        }
        match Arc::get_mut(&mut self.inner) {
            Some(inner) => {
                inner.tuning = tuning;
                // Measured choices belong to one tuning: the table for the new one.
                inner.autotune = inner.autotune.take().map(|t| {
                    TuneTable::open(
                        t.mode(),
                        t.path().and_then(Path::parent),
                        &inner.info,
                        &tuning,
                    )
                });
                Ok(self)
            }
            None => Err(Error::Usage(
                "the engine's tuning can only change before it is cloned".into(),
            )),
        }
    }

    /// The engine with measured kernel choices ([`crate::gpu::autotune`]) kept in `dir` (`None`:
    /// in memory only), before anything is built on it and before it is cloned. `Off` removes
    /// them.
    pub fn with_autotune(mut self, mode: AutotuneMode, dir: Option<&Path>) -> Result<Self> {
        if self.pipeline_count() != 0 {
            return Err(Error::Usage(
                "measured kernel choices can only be set before any pipeline is made".into(),
            ));
        }
        let table = (mode != AutotuneMode::Off)
            .then(|| TuneTable::open(mode, dir, &self.inner.info, &self.inner.tuning));
        match Arc::get_mut(&mut self.inner) {
            Some(inner) => {
                inner.autotune = table;
                Ok(self)
            }
            None => Err(Error::Usage(
                "measured kernel choices can only be set before the engine is cloned".into(),
            )),
        }
    }

    /// The measured kernel choices, when the engine uses any.
    pub fn autotune(&self) -> Option<&TuneTable> {
        self.inner.autotune.as_ref()
    }

    /// The kernel choices this engine makes (see [`Tuning`]): the adapter's class unless
    /// [`EngineOptions::tuning`] named another.
    pub fn tuning(&self) -> Tuning {
        self.inner.tuning
    }

    /// The device's features.
    pub fn features(&self) -> wgpu::Features {
        self.inner.device.features()
    }

    /// The device's limits.
    pub fn limits(&self) -> wgpu::Limits {
        self.inner.device.limits()
    }

    /// Whether the device can time dispatches (profiling).
    pub fn has_timestamps(&self) -> bool {
        self.features().contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Whether timestamps can be written between commands (not only around passes), which
    /// the profiler uses to time the texture-mirror copies.
    pub fn has_timestamps_between_commands(&self) -> bool {
        self.features()
            .contains(wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS)
    }

    /// Transient buffers (readback staging) reused across calls.
    pub fn pool(&self) -> &crate::gpu::BufferPool {
        &self.inner.pool
    }

    /// Bytes of every tensor buffer, texture mirror and staging buffer this engine has
    /// created (freed ones included); a plan's share is the growth across its construction.
    pub fn bytes_allocated(&self) -> u64 {
        self.inner.allocated.load(Ordering::Relaxed)
    }

    /// A 16-byte storage tensor for bindings a kernel's flags leave unread.
    pub fn unused_storage(&self) -> Result<GpuTensor> {
        if let Some(t) = self.inner.unused.get() {
            return Ok(t.clone());
        }
        let t = self.tensor("unused binding", &[4])?;
        Ok(self.inner.unused.get_or_init(|| t).clone())
    }

    /// A 16-byte storage tensor for written bindings whose stores a kernel's flags skip (a
    /// tensor of its own: WebGPU forbids two written bindings of one buffer in a dispatch).
    pub fn discarded_storage(&self) -> Result<GpuTensor> {
        if let Some(t) = self.inner.discarded.get() {
            return Ok(t.clone());
        }
        let t = self.tensor("discarded output", &[4])?;
        Ok(self.inner.discarded.get_or_init(|| t).clone())
    }

    pub(crate) fn count_allocation(&self, bytes: u64) {
        self.inner.allocated.fetch_add(bytes, Ordering::Relaxed);
    }

    /// What a model load on this engine is doing now: for a progress display on another
    /// thread while [`crate::Planner::load`] runs.
    pub fn load_progress(&self) -> super::LoadProgress {
        super::LoadProgress {
            step: self.inner.load_step.get(),
            pipelines: self.pipeline_count(),
        }
    }

    /// Marks `step` as in progress until the returned guard drops (then no step is).
    pub(crate) fn load_step(&self, step: super::LoadStep) -> super::progress::StepGuard<'_> {
        self.inner.load_step.set(Some(step));
        super::progress::StepGuard(&self.inner.load_step)
    }

    /// Whether the driver's pipeline cache came from an earlier run: `None` without a cache
    /// folder or where the backend keeps none (wgpu caches pipelines on Vulkan only).
    pub fn pipeline_cache_reused(&self) -> Option<bool> {
        self.inner.disk_cache.as_ref().map(|c| c.reused)
    }

    /// Runs `f` inside validation and out-of-memory error scopes: an error wgpu reports for
    /// what `f` created or submitted becomes [`Error::Gpu`] naming `context`, instead of
    /// reaching the device's uncaptured-error handler (which panics by default). The scopes
    /// are the calling thread's, so concurrent callers do not see each other's errors. The
    /// scopes resolve without waiting for the GPU on native backends.
    pub fn checked<T>(&self, context: &str, f: impl FnOnce() -> T) -> Result<T> {
        // WebGPU resolves a popped scope on the browser's event loop, which a blocking wait
        // would never let run: there errors go to the device's uncaptured-error handler (the
        // console by default, or the application's).
        if cfg!(target_arch = "wasm32") {
            return Ok(f());
        }
        let device = self.device();
        let memory = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let errors = [
            pollster::block_on(validation.pop()),
            pollster::block_on(memory.pop()),
        ];
        match errors.into_iter().flatten().next() {
            None => Ok(value),
            Some(e) => Err(Error::Gpu {
                context: context.to_string(),
                message: e.to_string(),
            }),
        }
    }
}

/// The choices for `class` on `device`, from its backend, features, limits and subgroup size.
fn device_tuning(class: AdapterClass, device: &wgpu::Device, info: &wgpu::AdapterInfo) -> Tuning {
    Tuning::new(
        class,
        info.backend,
        device.features(),
        &device.limits(),
        fixed_subgroup_size(info),
    )
}

/// The adapter's subgroup size where it has only one.
fn fixed_subgroup_size(info: &wgpu::AdapterInfo) -> Option<u32> {
    (info.subgroup_min_size == info.subgroup_max_size).then_some(info.subgroup_min_size)
}
