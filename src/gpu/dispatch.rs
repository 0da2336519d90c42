//! Recorded work: a dispatch is a pipeline, its tensors and a grid, all built ahead of time, so
//! encoding a frame only replays them.
//!
//! A dispatch records *which* tensors it reads and writes before any of them has memory: a plan
//! builds all its dispatches first, derives every intermediate's lifetime from these lists,
//! places the tensors (see `gpu::arena`), and only then binds. Binding creates the bind group
//! and the texture mirrors; a dispatch built on tensors that already have memory binds on first
//! use.

use std::sync::{Arc, OnceLock};

use crate::error::{Error, Result};
use crate::gpu::label::Label;
use crate::gpu::pipeline::Pipeline;
use crate::gpu::profiler::Profiler;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{Engine, GpuTensor, Precision};

/// Most workgroups allowed along one grid dimension (WebGPU's limit).
pub const MAX_GROUPS_PER_DIM: u32 = 65535;

/// One recorded compute dispatch: the pipeline, its tensor bindings and grid, bound to memory
/// once every tensor has it and then replayed by [`encode`] every frame.
#[derive(Debug)]
pub struct Dispatch {
    pub(crate) label: Label,
    pub(crate) pipeline: Arc<Pipeline>,
    /// The tensors after the uniform, in `@binding` order, with how the kernel uses each.
    pub(crate) bindings: Vec<(Access, GpuTensor)>,
    pub(crate) groups: [u32; 3],
    /// Floating-point operations this dispatch performs, for GFLOP/s reports.
    pub(crate) flops: f64,
    /// The uniform parameters, kept so a frame can change them without a new bind group.
    pub(crate) params: Option<wgpu::Buffer>,
    bound: OnceLock<Bound>,
}

#[derive(Debug)]
struct Bound {
    bind_group: wgpu::BindGroup,
    /// Tensors read through texture mirrors, refreshed from their buffers before the dispatch
    /// runs unless nothing has written them since their last refresh in the same encoding.
    refresh: Vec<GpuTensor>,
    /// Buffers the dispatch writes (its read-write bindings), which make their mirrors stale.
    writes: Vec<wgpu::Buffer>,
}

impl Dispatch {
    /// Where the dispatch belongs (stage, part, kernel), for profiles and schedule errors.
    pub fn label(&self) -> &Label {
        &self.label
    }

    /// The compiled variant, e.g. `matmul_tex::main[TM=8u,TN4=2u,WG_X=8u,WG_Y=4u]`.
    pub fn variant(&self) -> &str {
        &self.pipeline.name
    }

    /// Floating-point operations one run performs (an estimate from the wrapper), for GFLOP/s.
    pub fn flops(&self) -> f64 {
        self.flops
    }

    /// The workgroup grid; a zero anywhere means the dispatch records nothing.
    pub fn groups(&self) -> [u32; 3] {
        self.groups
    }

    /// The tensors whose contents the dispatch reads (storage or texture).
    pub fn reads(&self) -> impl Iterator<Item = &GpuTensor> {
        self.bindings
            .iter()
            .filter(|(a, _)| a.reads())
            .map(|(_, t)| t)
    }

    /// The tensors the dispatch writes.
    pub fn writes(&self) -> impl Iterator<Item = &GpuTensor> {
        self.bindings
            .iter()
            .filter(|(a, _)| a.writes())
            .map(|(_, t)| t)
    }

    /// Places the dispatch in a plan stage (replacing an earlier one).
    pub fn in_stage(mut self, stage: impl Into<std::borrow::Cow<'static, str>>) -> Self {
        self.label.stage = Some(stage.into());
        self
    }

    /// Places the dispatch in a part of a layer (replacing an earlier one).
    pub fn in_part(mut self, part: impl Into<std::borrow::Cow<'static, str>>) -> Self {
        self.label.part = Some(part.into());
        self
    }

    /// Creates the bind group (and any texture mirror it needs); every tensor must have memory
    /// by now. Binding twice does nothing.
    pub fn bind(&self, engine: &Engine) -> Result<()> {
        if self.bound.get().is_some() {
            return Ok(());
        }
        let bound = self.make_bind_group(engine)?;
        // A concurrent bind built an equivalent group; either serves.
        let _ = self.bound.set(bound);
        Ok(())
    }

    fn make_bind_group(&self, engine: &Engine) -> Result<Bound> {
        let name = &self.pipeline.name;
        let mut entries = Vec::with_capacity(self.bindings.len() + 1);
        if let Some(u) = &self.params {
            entries.push(wgpu::BindGroupEntry {
                binding: 0,
                resource: u.as_entire_binding(),
            });
        }
        let first = entries.len() as u32;
        let mut refresh: Vec<GpuTensor> = Vec::new();
        let mut writes = Vec::new();
        for (i, (access, t)) in self.bindings.iter().enumerate() {
            let storage = t.storage()?;
            if access.is_buffer() && access.writes() {
                writes.push(t.buffer()?.clone());
            }
            let resource = if *access == Access::TextureStore {
                let stored = storage
                    .mirror
                    .get()
                    .filter(|m| t.is_texture_only() && m.writable && m.precision == Precision::F32);
                let Some(mirror) = stored else {
                    return Err(Error::shape(
                        name.clone(),
                        format!(
                            "binding {} stores into tensor '{}' as a texture; only a tensor made by Engine::texture_tensor can be",
                            first + i as u32,
                            t.label()
                        ),
                    ));
                };
                wgpu::BindingResource::TextureView(&mirror.view)
            } else if *access == Access::Texture {
                let mirror = engine.mirror(name, t)?;
                let binding = first + i as u32;
                if let Some(format) = self.pipeline.reads.storage_format(binding) {
                    if mirror.texture.format() != format {
                        return Err(Error::shape(
                            name.clone(),
                            format!(
                                "binding {binding} reads tensor '{}' as a {format:?} storage texture; its mirror is {:?}",
                                t.label(),
                                mirror.texture.format()
                            ),
                        ));
                    }
                }
                // One refresh per mirror, of the longest extent bound (views of one tensor may
                // be bound side by side).
                let shares_mirror =
                    |r: &&mut GpuTensor| r.storage().is_ok_and(|s| Arc::ptr_eq(s, storage));
                if !t.is_texture_only() {
                    match refresh.iter_mut().find(shares_mirror) {
                        Some(r) if r.len() < t.len() => *r = t.clone(),
                        Some(_) => {}
                        None => refresh.push(t.clone()),
                    }
                }
                wgpu::BindingResource::TextureView(&mirror.view)
            } else {
                let buffer = t.buffer().map_err(|_| {
                    Error::shape(
                        name.clone(),
                        format!(
                            "binding {} needs a storage buffer, but tensor '{}' {:?} exists only as a texture (weights, or a texture-only intermediate)",
                            first + i as u32,
                            t.label(),
                            t.shape()
                        ),
                    )
                })?;
                // Bound to its own extent: a tensor sharing its buffer with a larger one sees
                // only its own bytes (a view, its whole tensor's).
                wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: 0,
                    size: std::num::NonZeroU64::new(t.size_bytes()),
                })
            };
            entries.push(wgpu::BindGroupEntry {
                binding: first + i as u32,
                resource,
            });
        }
        let bind_group = engine
            .device()
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(name),
                layout: &self.pipeline.layout,
                entries: &entries,
            });
        Ok(Bound {
            bind_group,
            refresh,
            writes,
        })
    }

    fn bound(&self) -> Result<&Bound> {
        self.bound.get().ok_or_else(|| {
            Error::shape(
                self.pipeline.name.clone(),
                "dispatch encoded before it was bound",
            )
        })
    }
}

/// Ingredients for one dispatch, checked against the kernel's declared bindings.
pub struct DispatchDesc<'a> {
    /// The entry point to run.
    pub kernel: &'a Kernel,
    /// The `// spec` constants of the variant to compile (empty: the shader's defaults).
    pub spec: Spec,
    /// Bytes of the kernel's uniform parameters, bound at binding 0 when the kernel has one.
    pub params: &'a [u8],
    /// Storage and texture bindings in `@binding` order after the uniform.
    pub tensors: &'a [&'a GpuTensor],
    /// Workgroups along x, y and z; each must be within the device's per-dimension limit.
    pub groups: [u32; 3],
    /// Floating-point operations the dispatch performs, for GFLOP/s reports.
    pub flops: f64,
}

impl Engine {
    /// Checks `desc` and records the dispatch; its bind group is made by [`Dispatch::bind`].
    pub fn dispatch(&self, desc: DispatchDesc<'_>) -> Result<Dispatch> {
        let with_uniform = desc.kernel.bindings.first() == Some(&Access::Uniform);
        let accesses = &desc.kernel.bindings[usize::from(with_uniform)..];
        if accesses.contains(&Access::Sampled) {
            return Err(Error::shape(
                desc.kernel.name,
                "a kernel reading an application's textures is bound per call, not through Engine::dispatch",
            ));
        }
        // Weights may have f16 mirrors, which a storage-texture read must declare.
        let f16_bindings = accesses
            .iter()
            .zip(desc.tensors)
            .enumerate()
            .filter(|(_, (a, t))| **a == Access::Texture && t.has_f16_mirror())
            .fold(0u32, |bits, (i, _)| {
                bits | 1 << (i + usize::from(with_uniform))
            });
        let pipeline =
            self.pipeline_reading(desc.kernel, &desc.spec, self.mirror_reads(f16_bindings))?;
        let name = &pipeline.name;
        if desc.tensors.len() != accesses.len() {
            return Err(Error::shape(
                name.clone(),
                format!(
                    "kernel takes {} tensor bindings, {} given",
                    accesses.len(),
                    desc.tensors.len()
                ),
            ));
        }
        if with_uniform && desc.params.len() != desc.kernel.params.size {
            return Err(Error::shape(
                name.clone(),
                format!(
                    "{} parameter bytes; the kernel's uniform has {}",
                    desc.params.len(),
                    desc.kernel.params.size
                ),
            ));
        }
        let max_groups = self.limits().max_compute_workgroups_per_dimension;
        if desc.groups.iter().any(|&g| g > max_groups) {
            return Err(Error::shape(
                name.clone(),
                format!(
                    "grid {:?} exceeds {max_groups} workgroups per dimension",
                    desc.groups
                ),
            ));
        }
        let max_binding = self.limits().max_storage_buffer_binding_size;
        for (t, access) in desc.tensors.iter().zip(accesses) {
            if !access.is_buffer() {
                continue;
            }
            if t.size_bytes() > max_binding {
                return Err(Error::BindingTooLarge {
                    kernel: name.clone(),
                    tensor: t.label().to_string(),
                    bytes: t.size_bytes(),
                    limit: max_binding,
                });
            }
            if t.is_texture_only() {
                return Err(Error::shape(
                    name.clone(),
                    format!(
                        "a storage binding needs a buffer, but tensor '{}' {:?} exists only as a texture (weights, or a texture-only intermediate)",
                        t.label(),
                        t.shape()
                    ),
                ));
            }
        }
        let params = with_uniform.then(|| {
            let size = (desc.params.len().max(16)).next_multiple_of(16);
            let mut bytes = desc.params.to_vec();
            bytes.resize(size, 0);
            let buffer = self.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: size as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.queue().write_buffer(&buffer, 0, &bytes);
            buffer
        });
        Ok(Dispatch {
            label: Label::kernel(desc.kernel.name),
            bindings: accesses
                .iter()
                .zip(desc.tensors)
                .map(|(a, t)| (*a, (*t).clone()))
                .collect(),
            pipeline,
            groups: desc.groups,
            flops: desc.flops,
            params,
            bound: OnceLock::new(),
        })
    }

    /// Rewrites a dispatch's uniform parameters (same layout and size as when it was built);
    /// lands before the next submit.
    pub fn update_params(&self, d: &Dispatch, params: &[u8]) -> Result<()> {
        let Some(buffer) = &d.params else {
            return Err(Error::shape(
                d.variant().to_string(),
                "kernel has no parameters",
            ));
        };
        if params.len() as u64 > buffer.size() {
            return Err(Error::shape(
                d.variant().to_string(),
                format!(
                    "{} parameter bytes for a {}-byte uniform",
                    params.len(),
                    buffer.size()
                ),
            ));
        }
        self.queue().write_buffer(buffer, 0, params);
        Ok(())
    }

    /// Encodes `work` into one command buffer, submits it and waits for the GPU.
    pub fn run(&self, work: &[&Dispatch]) -> Result<()> {
        let mut encoder = self.device().create_command_encoder(&Default::default());
        encode(self, &mut encoder, work.iter().copied(), None)?;
        self.checked("submit", || self.queue().submit([encoder.finish()]))?;
        self.device()
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Readback(e.to_string()))?;
        Ok(())
    }
}

/// Records `work` in order, binding what is not bound yet. Without a profiler consecutive
/// dispatches share one compute pass, broken only where a texture mirror must be refreshed (a
/// copy cannot sit inside a pass); with one, each dispatch gets its own pass bracketed by
/// timestamps.
pub fn encode<'a>(
    engine: &Engine,
    encoder: &mut wgpu::CommandEncoder,
    work: impl IntoIterator<Item = &'a Dispatch>,
    profiler: Option<&mut Profiler>,
) -> Result<()> {
    let work: Vec<&Dispatch> = work.into_iter().collect();
    let mut bound = Vec::with_capacity(work.len());
    for d in &work {
        d.bind(engine)?;
        bound.push(d.bound()?);
    }
    let copies = stale_mirrors(&bound);
    match profiler {
        None => {
            let mut at = 0;
            while at < work.len() {
                record_refreshes(encoder, &copies[at]);
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("dsup-wgpu"),
                    timestamp_writes: None,
                });
                record(&mut pass, work[at], bound[at]);
                at += 1;
                while at < work.len() && copies[at].is_empty() {
                    record(&mut pass, work[at], bound[at]);
                    at += 1;
                }
            }
        }
        Some(prof) => {
            for ((d, b), stale) in work.iter().zip(&bound).zip(&copies) {
                match refresh_bytes(stale) {
                    0 => record_refreshes(encoder, stale),
                    bytes => prof.time_copies(encoder, &d.label, bytes as f64, |e| {
                        record_refreshes(e, stale)
                    }),
                }
                let name = d.label.to_string();
                let writes = prof.next_pass(&d.label, d.flops);
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&name),
                    timestamp_writes: writes,
                });
                record(&mut pass, d, b);
            }
            prof.resolve(encoder);
        }
    }
    Ok(())
}

/// For each dispatch, the mirrors to refresh before it: those it reads that are not known to
/// match their buffer over the reader's extent. At the start of an encoding nothing is known
/// (the queue may have written any buffer); a refresh makes the refreshed texels current (a
/// shorter tenant's refresh leaves a longer one's tail stale) and a dispatch writing a buffer
/// makes all of its mirror stale.
fn stale_mirrors<'a>(work: &[&'a Bound]) -> Vec<Vec<&'a GpuTensor>> {
    let mut current: Vec<(&wgpu::Buffer, usize)> = Vec::new();
    work.iter()
        .map(|d| {
            let mut stale = Vec::new();
            for t in &d.refresh {
                let Ok(buffer) = t.buffer() else { continue };
                let texels = t.len().div_ceil(4);
                match current.iter_mut().find(|(b, _)| *b == buffer) {
                    Some((_, fresh)) if *fresh >= texels => {}
                    Some((_, fresh)) => {
                        *fresh = texels;
                        stale.push(t);
                    }
                    None => {
                        current.push((buffer, texels));
                        stale.push(t);
                    }
                }
            }
            current.retain(|(b, _)| !d.writes.contains(b));
            stale
        })
        .collect()
}

/// Bytes the refreshes of `stale` copy (each reader's extent, capped at its mirror).
fn refresh_bytes(stale: &[&GpuTensor]) -> u64 {
    stale
        .iter()
        .filter_map(|t| {
            let storage = t.storage().ok()?;
            storage.buffer.as_ref()?;
            let m = storage.mirror.get()?;
            Some(u64::from(m.texels.min(t.len().div_ceil(4) as u32)) * 16)
        })
        .sum()
}

fn record_refreshes(encoder: &mut wgpu::CommandEncoder, stale: &[&GpuTensor]) {
    for t in stale {
        let Ok(storage) = t.storage() else { continue };
        if let (Some(m), Some(buffer)) = (storage.mirror.get(), &storage.buffer) {
            m.record_refresh(encoder, buffer, t.len().div_ceil(4) as u32);
        }
    }
}

fn record(pass: &mut wgpu::ComputePass<'_>, d: &Dispatch, bound: &Bound) {
    if d.groups.contains(&0) {
        return;
    }
    pass.set_pipeline(d.pipeline.compute());
    pass.set_bind_group(0, &bound.bind_group, &[]);
    pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
}

/// Splits `total` workgroups into a 2-D grid that respects the per-dimension limit; kernels
/// recover the linear index as `id.x + id.y * num_workgroups.x`.
pub fn grid_2d(total: u32) -> [u32; 3] {
    if total <= MAX_GROUPS_PER_DIM {
        [total, 1, 1]
    } else {
        let y = total.div_ceil(MAX_GROUPS_PER_DIM);
        [total.div_ceil(y), y, 1]
    }
}
