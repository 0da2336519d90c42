//! Recorded work: a dispatch is a pipeline, its bind group and a grid, all built ahead of time,
//! so encoding a frame only replays them.

use std::borrow::Cow;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::engine::Pipeline;
use crate::gpu::profiler::Profiler;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{Engine, GpuTensor};

/// Most workgroups allowed along one grid dimension (WebGPU's limit).
pub const MAX_GROUPS_PER_DIM: u32 = 65535;

#[derive(Debug)]
pub struct Dispatch {
    pub(crate) label: Cow<'static, str>,
    pub(crate) pipeline: Arc<Pipeline>,
    pub(crate) bind_group: wgpu::BindGroup,
    pub(crate) groups: [u32; 3],
    /// Floating-point operations this dispatch performs, for GFLOP/s reports.
    pub(crate) flops: f64,
    /// The uniform parameters, kept so a frame can change them without a new bind group.
    pub(crate) params: Option<wgpu::Buffer>,
    /// Tensors read through texture mirrors, refreshed from their buffers before the dispatch
    /// runs unless nothing has written them since their last refresh in the same encoding.
    pub(crate) refresh: Vec<GpuTensor>,
    /// Buffers the dispatch writes (its read-write bindings), which make their mirrors stale.
    pub(crate) writes: Vec<wgpu::Buffer>,
}

impl Dispatch {
    pub fn label(&self) -> &str {
        &self.label
    }

    pub fn flops(&self) -> f64 {
        self.flops
    }

    pub fn groups(&self) -> [u32; 3] {
        self.groups
    }

    pub fn with_label(mut self, label: impl Into<Cow<'static, str>>) -> Self {
        self.label = label.into();
        self
    }
}

/// Ingredients for one dispatch, checked against the kernel's declared bindings.
pub struct DispatchDesc<'a> {
    pub kernel: &'a Kernel,
    pub spec: Spec,
    /// Bytes of the kernel's uniform parameters, bound at binding 0 when the kernel has one.
    pub params: &'a [u8],
    /// Storage and texture bindings in `@binding` order after the uniform.
    pub tensors: &'a [&'a GpuTensor],
    pub groups: [u32; 3],
    pub flops: f64,
}

impl Engine {
    pub fn dispatch(&self, desc: DispatchDesc<'_>) -> Result<Dispatch> {
        let pipeline = self.pipeline(desc.kernel, &desc.spec)?;
        let with_uniform = desc.kernel.bindings.first() == Some(&Access::Uniform);
        let storage_count = desc.kernel.bindings.len() - usize::from(with_uniform);
        if desc.tensors.len() != storage_count {
            return Err(Error::shape(
                pipeline.name.clone(),
                format!(
                    "kernel takes {storage_count} tensor bindings, {} given",
                    desc.tensors.len()
                ),
            ));
        }
        let max_groups = self.limits().max_compute_workgroups_per_dimension;
        if desc.groups.iter().any(|&g| g > max_groups) {
            return Err(Error::shape(
                pipeline.name.clone(),
                format!(
                    "grid {:?} exceeds {max_groups} workgroups per dimension",
                    desc.groups
                ),
            ));
        }
        let max_binding = self.limits().max_storage_buffer_binding_size;
        let accesses = &desc.kernel.bindings[usize::from(with_uniform)..];
        for (t, access) in desc.tensors.iter().zip(accesses) {
            if *access != Access::Texture && t.size_bytes() > max_binding {
                return Err(Error::shape(
                    pipeline.name.clone(),
                    format!(
                        "a {} byte buffer exceeds max_storage_buffer_binding_size {max_binding}",
                        t.size_bytes()
                    ),
                ));
            }
        }
        let uniform = with_uniform.then(|| {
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
        let mut entries = Vec::with_capacity(desc.kernel.bindings.len());
        if let Some(u) = &uniform {
            entries.push(wgpu::BindGroupEntry {
                binding: 0,
                resource: u.as_entire_binding(),
            });
        }
        let first = entries.len() as u32;
        let mut refresh = Vec::new();
        let mut writes = Vec::new();
        for (i, (t, access)) in desc.tensors.iter().zip(accesses).enumerate() {
            if *access == Access::ReadWrite {
                writes.push(t.buffer.clone());
            }
            let resource = if *access == Access::Texture {
                let mirror = self.mirror(&pipeline.name, t)?;
                if !t.texture_only && !refresh.iter().any(|r: &GpuTensor| r.buffer == t.buffer) {
                    refresh.push((*t).clone());
                }
                wgpu::BindingResource::TextureView(&mirror.view)
            } else if t.texture_only {
                return Err(Error::shape(
                    pipeline.name.clone(),
                    format!(
                        "binding {} needs a storage buffer, but tensor {:?} exists only as a texture (weights)",
                        first + i as u32,
                        t.shape()
                    ),
                ));
            } else {
                t.buffer.as_entire_binding()
            };
            entries.push(wgpu::BindGroupEntry {
                binding: first + i as u32,
                resource,
            });
        }
        let bind_group = self.device().create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&pipeline.name),
            layout: &pipeline.layout,
            entries: &entries,
        });
        Ok(Dispatch {
            label: Cow::Owned(pipeline.name.clone()),
            pipeline,
            bind_group,
            groups: desc.groups,
            flops: desc.flops,
            params: uniform,
            refresh,
            writes,
        })
    }

    /// Rewrites a dispatch's uniform parameters (same layout and size as when it was built);
    /// lands before the next submit.
    pub fn update_params(&self, d: &Dispatch, params: &[u8]) -> Result<()> {
        let Some(buffer) = &d.params else {
            return Err(Error::shape(
                d.label().to_string(),
                "kernel has no parameters",
            ));
        };
        if params.len() as u64 > buffer.size() {
            return Err(Error::shape(
                d.label().to_string(),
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
        encode(&mut encoder, work.iter().copied(), None);
        let scope = self
            .device()
            .push_error_scope(wgpu::ErrorFilter::Validation);
        self.queue().submit([encoder.finish()]);
        if let Some(err) = pollster::block_on(scope.pop()) {
            return Err(Error::Validation {
                context: "submit".into(),
                message: err.to_string(),
            });
        }
        self.device()
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Readback(e.to_string()))?;
        Ok(())
    }
}

/// Records `work` in order. Without a profiler consecutive dispatches share one compute pass,
/// broken only where a texture mirror must be refreshed (a copy cannot sit inside a pass); with
/// one, each dispatch gets its own pass bracketed by timestamps.
pub fn encode<'a>(
    encoder: &mut wgpu::CommandEncoder,
    work: impl IntoIterator<Item = &'a Dispatch>,
    profiler: Option<&mut Profiler>,
) {
    let work: Vec<&Dispatch> = work.into_iter().collect();
    let copies = stale_mirrors(&work);
    match profiler {
        None => {
            let mut at = 0;
            while at < work.len() {
                record_refreshes(encoder, &copies[at]);
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("dsup-wgpu"),
                    timestamp_writes: None,
                });
                record(&mut pass, work[at]);
                at += 1;
                while at < work.len() && copies[at].is_empty() {
                    record(&mut pass, work[at]);
                    at += 1;
                }
            }
        }
        Some(prof) => {
            for (d, stale) in work.iter().zip(&copies) {
                record_refreshes(encoder, stale);
                let writes = prof.next_pass(d.label(), d.flops);
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(d.label()),
                    timestamp_writes: writes,
                });
                record(&mut pass, d);
            }
            prof.resolve(encoder);
        }
    }
}

/// For each dispatch, the mirrors to refresh before it: those it reads that are not known to
/// match their buffer. At the start of an encoding nothing is known (the queue may have written
/// any buffer); a refresh makes a mirror current and a dispatch writing a buffer makes it stale.
fn stale_mirrors<'a>(work: &[&'a Dispatch]) -> Vec<Vec<&'a GpuTensor>> {
    let mut current: Vec<&wgpu::Buffer> = Vec::new();
    work.iter()
        .map(|d| {
            let stale: Vec<&GpuTensor> = d
                .refresh
                .iter()
                .filter(|t| !current.contains(&&t.buffer))
                .collect();
            current.extend(stale.iter().map(|t| &t.buffer));
            current.retain(|b| !d.writes.contains(b));
            stale
        })
        .collect()
}

fn record_refreshes(encoder: &mut wgpu::CommandEncoder, stale: &[&GpuTensor]) {
    for t in stale {
        if let Some(m) = t.mirror.get() {
            m.record_refresh(encoder, &t.buffer, t.len().div_ceil(4) as u32);
        }
    }
}

fn record(pass: &mut wgpu::ComputePass<'_>, d: &Dispatch) {
    if d.groups.contains(&0) {
        return;
    }
    pass.set_pipeline(&d.pipeline.pipeline);
    pass.set_bind_group(0, &d.bind_group, &[]);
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
