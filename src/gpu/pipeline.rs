//! Pipelines: a kernel variant's source expanded, its layouts, its compilation (at once, or
//! deferred and compiled together on several threads), and the engine's cache of them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::gpu::lock;
use crate::gpu::shader::{specialise, Access, Kernel, MirrorReads, Spec};
use crate::gpu::Engine;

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

/// A pipeline is its kernel variant (source, entry, bindings, own constants: all of it), the
/// caller's constants and the mirror reads; two variants differing anywhere never share one.
pub(super) type PipelineKey = (Kernel, Spec, MirrorReads);

impl Engine {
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
        let key = (*kernel, spec.clone(), reads);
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
        self.compile_all(&pending)
    }

    /// The browser has no threads to spare (and its wgpu handles are not `Send`): one by one.
    #[cfg(target_arch = "wasm32")]
    fn compile_all(&self, pending: &[Arc<Pipeline>]) -> Result<()> {
        pending.iter().try_for_each(|p| self.compile(p))
    }

    #[cfg(not(target_arch = "wasm32"))]
    fn compile_all(&self, pending: &[Arc<Pipeline>]) -> Result<()> {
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
                            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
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

    /// Pipelines built so far.
    pub fn pipeline_count(&self) -> usize {
        self.lock_pipelines().len()
    }

    /// The specialisations compiled so far of each kernel, by kernel name (which variants a
    /// tuning picked, e.g. `matmul_staged` on GPUs).
    pub fn pipelines_per_kernel(&self) -> std::collections::BTreeMap<&'static str, Vec<Spec>> {
        let mut out = std::collections::BTreeMap::<&'static str, Vec<Spec>>::new();
        for (kernel, spec, _) in self.lock_pipelines().keys() {
            out.entry(kernel.name).or_default().push(spec.clone());
        }
        // One specialisation may have been built for several mirror formats.
        for specs in out.values_mut() {
            specs.sort();
            specs.dedup();
        }
        out
    }

    fn lock_pipelines(&self) -> std::sync::MutexGuard<'_, HashMap<PipelineKey, Arc<Pipeline>>> {
        // A panic while holding the lock leaves a map that is still consistent.
        lock(&self.inner.pipelines)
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
