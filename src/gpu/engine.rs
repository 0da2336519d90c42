//! The device, its queue, and everything that is created once per device: pipelines and their
//! bind-group layouts.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::gpu::adapter;
#[cfg(not(target_arch = "wasm32"))]
use crate::gpu::adapter::EngineOptions;
use crate::gpu::autotune::{AutotuneMode, TuneTable};
use crate::gpu::pipeline_cache::DiskCache;
use crate::gpu::shader::{specialise, Access, Kernel, MirrorReads, Spec};
use crate::gpu::tuning::{AdapterClass, Tuning};
use crate::gpu::GpuTensor;

/// A compiled kernel variant with the layout its bind groups must follow.
#[derive(Debug)]
pub struct Pipeline {
    pub(crate) name: String,
    /// Set once, by whichever thread compiles it first (others wait for it): the pipeline, or
    /// the compiler's message.
    compiled: std::sync::OnceLock<std::result::Result<wgpu::ComputePipeline, String>>,
    /// What compiling takes, until it is done (see [`Engine::defer_compiles`]).
    pending: Mutex<Option<Compile>>,
    pub(crate) layout: wgpu::BindGroupLayout,
    /// How the kernel reads its mirrors, which their formats must match.
    pub(crate) reads: MirrorReads,
}

/// A pipeline's shader source and layout, not compiled yet.
#[derive(Debug)]
struct Compile {
    source: String,
    entry: &'static str,
    layout: wgpu::PipelineLayout,
    dumped: Option<PathBuf>,
}

impl Pipeline {
    /// The compiled pipeline. Loads compile every deferred pipeline (reporting errors) before
    /// the first dispatch, so one missing here is an engine bug, not bad input.
    pub(crate) fn compute(&self) -> &wgpu::ComputePipeline {
        match self.compiled.get() {
            Some(Ok(p)) => p,
            _ => panic!(
                "pipeline {} was dispatched without a compiled pipeline (Engine::compile_pending)",
                self.name
            ),
        }
    }
}

type PipelineKey = (&'static str, &'static str, Spec, MirrorReads);

/// Owns (or borrows, via [`Engine::from_device`]) a wgpu device and caches every pipeline built
/// on it. Cloning is cheap: clones share the device and the cache.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

struct Inner {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    tuning: Tuning,
    pipelines: Mutex<HashMap<PipelineKey, Arc<Pipeline>>>,
    pool: crate::gpu::BufferPool,
    /// Bytes of every tensor buffer, texture mirror and staging buffer created so far.
    allocated: std::sync::atomic::AtomicU64,
    disk_cache: Option<DiskCache>,
    /// Measured kernel choices (see [`crate::gpu::autotune`]); `None`: the built-in rules.
    autotune: Option<TuneTable>,
    unused: std::sync::OnceLock<GpuTensor>,
    discarded: std::sync::OnceLock<GpuTensor>,
    /// `$DSUP_DUMP_SHADERS`: where every expanded shader source is written before it compiles,
    /// so a compiler message's line number can be read against it.
    dump_dir: Option<PathBuf>,
    load_step: super::progress::StepCell,
    /// Pipelines threads asked for under `defer_compiles` and not compiled yet, by thread.
    deferred: Mutex<Vec<(std::thread::ThreadId, Arc<Pipeline>)>>,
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
    #[cfg(not(target_arch = "wasm32"))]
    pub fn new(opts: &EngineOptions) -> Result<Self> {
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
            return Err(Error::Input(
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
            None => Err(Error::Input(
                "the engine's tuning can only change before it is cloned".into(),
            )),
        }
    }

    /// The engine with measured kernel choices ([`crate::gpu::autotune`]) kept in `dir` (`None`:
    /// in memory only), before anything is built on it and before it is cloned. `Off` removes
    /// them.
    pub fn with_autotune(mut self, mode: AutotuneMode, dir: Option<&Path>) -> Result<Self> {
        if self.pipeline_count() != 0 {
            return Err(Error::Input(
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
            None => Err(Error::Input(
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

    /// The compiled pipeline for `kernel` specialised by `spec`, built on first request, reading
    /// its mirrors as this engine's tuning does, all of them `rgba32float` (activations).
    pub fn pipeline(&self, kernel: &Kernel, spec: &Spec) -> Result<Arc<Pipeline>> {
        self.pipeline_reading(kernel, spec, self.mirror_reads(0))
    }

    /// How this engine's kernels read mirrors, given the bindings whose mirrors are
    /// `rgba16float` (bit `b`: binding `b`); only storage-texture reads tell the formats apart.
    pub fn mirror_reads(&self, f16_bindings: u32) -> MirrorReads {
        if self.tuning().storage_mirrors {
            MirrorReads::Storage { f16_bindings }
        } else {
            MirrorReads::Sampled
        }
    }

    /// The compiled pipeline for `kernel` specialised by `spec` reading its mirrors as
    /// `reads` says, built on first request.
    pub fn pipeline_reading(
        &self,
        kernel: &Kernel,
        spec: &Spec,
        reads: MirrorReads,
    ) -> Result<Arc<Pipeline>> {
        let key = (kernel.name, kernel.entry, spec.clone(), reads);
        let deferring = DEFERRING.with(|d| d.get() > 0);
        let cached = self.lock_pipelines().get(&key).cloned();
        if let Some(p) = cached {
            // Another thread's deferred pipeline: compiled for this one now, or with this
            // thread's own.
            if !deferring || p.compiled.get().is_some() {
                // Compiled (or failed: its error again), or compiled now for this thread.
                self.compile(&p)?;
            } else {
                self.defer(&p);
            }
            return Ok(p);
        }
        let built = Arc::new(self.build_pipeline(kernel, spec, reads)?);
        if deferring {
            self.defer(&built);
        } else {
            self.compile(&built)?;
        }
        self.lock_pipelines().insert(key, built.clone());
        Ok(built)
    }

    /// Until the guard drops, pipelines this thread asks for are prepared (source, layouts)
    /// but not compiled; [`Engine::compile_pending`] then compiles them on several threads at
    /// once (drivers compile at pipeline creation: a load's pipelines are much of its cold
    /// start). Other threads' pipelines are compiled as they ask, and a pipeline this thread
    /// deferred is compiled for another thread that asks for it meanwhile.
    pub fn defer_compiles(&self) -> DeferGuard<'_> {
        DEFERRING.with(|d| d.set(d.get() + 1));
        DeferGuard(self)
    }

    fn defer(&self, p: &Arc<Pipeline>) {
        lock(&self.inner.deferred).push((std::thread::current().id(), p.clone()));
    }

    /// Compiles every pipeline this thread asked for under [`Engine::defer_compiles`], on up to
    /// one thread per CPU (at most 8; one another thread is compiling is waited for); the first
    /// compiler error is returned, naming its kernel.
    pub fn compile_pending(&self) -> Result<()> {
        let me = std::thread::current().id();
        let pending: Vec<Arc<Pipeline>> = {
            let mut all = lock(&self.inner.deferred);
            let (mine, others) = std::mem::take(&mut *all)
                .into_iter()
                .partition(|(t, _)| *t == me);
            *all = others;
            mine.into_iter().map(|(_, p)| p).collect()
        };
        if pending.is_empty() {
            return Ok(());
        }
        let threads = std::thread::available_parallelism()
            .map_or(2, |n| n.get())
            .clamp(1, 8)
            .min(pending.len());
        let next = std::sync::atomic::AtomicUsize::new(0);
        let errors: Vec<Error> = std::thread::scope(|s| {
            let workers: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        let mut errors = Vec::new();
                        loop {
                            let i = next.fetch_add(1, Ordering::Relaxed);
                            let Some(p) = pending.get(i) else { break };
                            if let Err(e) = self.compile(p) {
                                errors.push(e);
                            }
                        }
                        errors
                    })
                })
                .collect();
            workers
                .into_iter()
                .flat_map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        });
        match errors.into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Compiles `p` unless it is (a thread that finds another compiling it waits for it).
    fn compile(&self, p: &Pipeline) -> Result<()> {
        let result = p.compiled.get_or_init(|| match lock(&p.pending).take() {
            Some(c) => self.compile_now(&p.name, c),
            None => Err("its source was already taken by a compile that did not finish".into()),
        });
        match result {
            Ok(_) => Ok(()),
            Err(message) => Err(Error::Shader {
                kernel: p.name.clone(),
                message: message.clone(),
            }),
        }
    }

    /// The shader module and compute pipeline of `c`, inside this thread's error scope.
    fn compile_now(
        &self,
        name: &str,
        c: Compile,
    ) -> std::result::Result<wgpu::ComputePipeline, String> {
        let device = &self.inner.device;
        // No scope on WebGPU (see `checked`): a compile error reaches the uncaptured-error handler.
        let scope = (!cfg!(target_arch = "wasm32"))
            .then(|| device.push_error_scope(wgpu::ErrorFilter::Validation));
        // Loop bounding (a hidden counter naga adds to every loop) cost the register-tiled
        // matmul a fifth of its speed on lavapipe. Every loop in shaders/ has a uniform, finite
        // bound, so it is off; bounds checks stay on (turning them off measured no difference).
        let checks = wgpu::ShaderRuntimeChecks {
            bounds_checks: true,
            force_loop_bounding: false,
            ..wgpu::ShaderRuntimeChecks::checked()
        };
        // SAFETY: the only check disabled is loop bounding; see above.
        let module = unsafe {
            device.create_shader_module_trusted(
                wgpu::ShaderModuleDescriptor {
                    label: Some(name),
                    source: wgpu::ShaderSource::Wgsl(c.source.into()),
                },
                checks,
            )
        };
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(name),
            layout: Some(&c.layout),
            module: &module,
            entry_point: Some(c.entry),
            compilation_options: Default::default(),
            cache: self.inner.disk_cache.as_ref().map(|d| &d.cache),
        });
        match scope.and_then(|s| pollster::block_on(s.pop())) {
            None => Ok(pipeline),
            Some(err) => Err(match c.dumped {
                Some(path) => format!("{err} (expanded source: {})", path.display()),
                None => format!("{err} (set DSUP_DUMP_SHADERS=DIR to keep the expanded source)"),
            }),
        }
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

    /// Pipelines built so far.
    pub fn pipeline_count(&self) -> usize {
        self.lock_pipelines().len()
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

    /// The specialisations compiled so far of each kernel, by kernel name (which variants a
    /// tuning picked, e.g. `matmul_staged` on GPUs).
    pub fn pipelines_per_kernel(&self) -> std::collections::BTreeMap<&'static str, Vec<Spec>> {
        let mut out = std::collections::BTreeMap::<&'static str, Vec<Spec>>::new();
        for (name, _, spec, _) in self.lock_pipelines().keys() {
            out.entry(*name).or_default().push(spec.clone());
        }
        // One specialisation may have been built for several mirror formats.
        for specs in out.values_mut() {
            specs.sort();
            specs.dedup();
        }
        out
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

    fn lock_pipelines(&self) -> std::sync::MutexGuard<'_, HashMap<PipelineKey, Arc<Pipeline>>> {
        // A panic while holding the lock leaves a map that is still consistent.
        self.inner
            .pipelines
            .lock()
            .unwrap_or_else(|poison| poison.into_inner())
    }

    fn build_pipeline(&self, kernel: &Kernel, spec: &Spec, reads: MirrorReads) -> Result<Pipeline> {
        let name = if spec.is_empty() {
            format!("{}::{}", kernel.name, kernel.entry)
        } else {
            let parts: Vec<String> = spec.entries().map(|(k, v)| format!("{k}={v}")).collect();
            format!("{}::{}[{}]", kernel.name, kernel.entry, parts.join(","))
        };
        // The read mode makes another pipeline of the same spec: its name (dumps, profiles,
        // errors) says so where it is not the plain case of sampled or all-f32 storage reads.
        let name = match reads {
            MirrorReads::Storage { f16_bindings } if f16_bindings != 0 => {
                let f16: Vec<String> = (0..32)
                    .filter(|b| f16_bindings >> b & 1 == 1)
                    .map(|b| b.to_string())
                    .collect();
                format!("{name}{{f16-mirrors={}}}", f16.join("-"))
            }
            _ => name,
        };
        let source = specialise(kernel, spec, reads).map_err(|message| Error::Shader {
            kernel: name.clone(),
            message,
        })?;
        let dumped = match &self.inner.dump_dir {
            Some(dir) => Some(dump_shader(dir, &name, &source)?),
            None => None,
        };
        let device = &self.inner.device;
        let entries: Vec<wgpu::BindGroupLayoutEntry> = kernel
            .bindings
            .iter()
            .enumerate()
            .map(|(i, access)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: match access {
                    Access::Uniform => wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    Access::Read | Access::ReadWrite | Access::Update => {
                        wgpu::BindingType::Buffer {
                            ty: wgpu::BufferBindingType::Storage {
                                read_only: *access == Access::Read,
                            },
                            has_dynamic_offset: false,
                            min_binding_size: None,
                        }
                    }
                    Access::TextureStore => wgpu::BindingType::StorageTexture {
                        access: wgpu::StorageTextureAccess::WriteOnly,
                        format: wgpu::TextureFormat::Rgba32Float,
                        view_dimension: wgpu::TextureViewDimension::D2,
                    },
                    Access::Texture | Access::Sampled => {
                        match (access, reads.storage_format(i as u32)) {
                            (Access::Texture, Some(format)) => wgpu::BindingType::StorageTexture {
                                access: wgpu::StorageTextureAccess::ReadOnly,
                                format,
                                view_dimension: wgpu::TextureViewDimension::D2,
                            },
                            _ => wgpu::BindingType::Texture {
                                sample_type: wgpu::TextureSampleType::Float { filterable: false },
                                view_dimension: wgpu::TextureViewDimension::D2,
                                multisampled: false,
                            },
                        }
                    }
                },
                count: None,
            })
            .collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(&name),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(&name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        Ok(Pipeline {
            name,
            compiled: Default::default(),
            pending: Mutex::new(Some(Compile {
                source,
                entry: kernel.entry,
                layout: pipeline_layout,
                dumped,
            })),
            layout,
            reads,
        })
    }
}

/// Ends [`Engine::defer_compiles`]: pipelines asked for later are compiled at once again.
pub struct DeferGuard<'e>(&'e Engine);

impl Drop for DeferGuard<'_> {
    fn drop(&mut self) {
        let _ = self.0;
        DEFERRING.with(|d| d.set(d.get().saturating_sub(1)));
    }
}

thread_local! {
    /// How many [`DeferGuard`]s this thread holds.
    static DEFERRING: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Writes `source` to `dir/<name>.wgsl`, the variant's name made file-safe.
fn dump_shader(dir: &Path, name: &str, source: &str) -> Result<PathBuf> {
    let file: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "=_-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let path = dir.join(format!("{file}.wgsl"));
    std::fs::create_dir_all(dir)
        .and_then(|()| std::fs::write(&path, source))
        .map_err(|e| Error::File {
            path: path.clone(),
            detail: format!("cannot dump the expanded shader (DSUP_DUMP_SHADERS): {e}"),
        })?;
    Ok(path)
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
