//! GPU timestamps around each dispatch, for per-kernel and per-stage timing.

use crate::error::Result;
use crate::gpu::{Engine, Label};

/// One timed entry: the dispatch label, its GPU time and its floating-point work.
#[derive(Clone, Debug)]
pub struct Timing {
    /// The timed dispatch's label.
    pub label: Label,
    /// GPU time between the pass's begin and end timestamps, nanoseconds.
    pub nanos: f64,
    /// The dispatch's floating-point operations.
    pub flops: f64,
    /// Bytes copied, for a timed group of texture-mirror refreshes (0 for a dispatch).
    pub bytes: f64,
}

impl Timing {
    /// Throughput in GFLOP/s (FLOPs per nanosecond); 0 when no time was measured.
    pub fn gflops(&self) -> f64 {
        if self.nanos > 0.0 {
            self.flops / self.nanos
        } else {
            0.0
        }
    }
}

/// Timestamp queries for up to a fixed number of dispatches per encoding: [`encode`] with a
/// profiler gives each dispatch its own timed pass (those past the capacity run untimed), and
/// [`Profiler::finish`] reads the times back. Made [`Profiler::with_copies`] on a device that
/// writes timestamps between commands (`TIMESTAMP_QUERY_INSIDE_ENCODERS`), it also times the
/// buffer-to-texture copies that refresh a dispatch's mirrors, as a `mirror_refresh` part of
/// the dispatch's stage; otherwise they fall between the timed passes.
///
/// [`encode`]: crate::gpu::encode
pub struct Profiler {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    staging: wgpu::Buffer,
    capacity: u32,
    entries: Vec<(Label, f64, f64)>,
    period_ns: f32,
    time_copies: bool,
}

impl Profiler {
    /// `None` when the device has no timestamp queries.
    pub fn new(engine: &Engine, max_dispatches: u32) -> Option<Self> {
        if !engine.has_timestamps() {
            return None;
        }
        let count = max_dispatches.max(1) * 2;
        let device = engine.device();
        let queries = device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let bytes = u64::from(count) * 8;
        let resolve = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps-resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let staging = engine.staging(bytes);
        Some(Self {
            queries,
            resolve,
            staging,
            capacity: max_dispatches.max(1),
            entries: Vec::new(),
            period_ns: engine.queue().get_timestamp_period(),
            time_copies: false,
        })
    }

    /// As [`Profiler::new`], and also timing each dispatch's mirror refreshes (room for as
    /// many refresh groups as dispatches) where the device allows.
    pub fn with_copies(engine: &Engine, max_dispatches: u32) -> Option<Self> {
        let mut p = Self::new(engine, max_dispatches.max(1).saturating_mul(2))?;
        p.time_copies = engine.has_timestamps_between_commands();
        Some(p)
    }

    /// Records `copy` (the refreshes before the dispatch labelled `reader`, `bytes` in all)
    /// between two timestamps when the device can write them there; else just records it.
    pub(crate) fn time_copies(
        &mut self,
        encoder: &mut wgpu::CommandEncoder,
        reader: &Label,
        bytes: f64,
        copy: impl FnOnce(&mut wgpu::CommandEncoder),
    ) {
        let i = self.entries.len() as u32;
        if !self.time_copies || i >= self.capacity {
            copy(encoder);
            return;
        }
        let label = Label {
            stage: reader.stage.clone(),
            part: Some("mirror_refresh".into()),
            kernel: "copy".into(),
        };
        self.entries.push((label, 0.0, bytes));
        encoder.write_timestamp(&self.queries, 2 * i);
        copy(encoder);
        encoder.write_timestamp(&self.queries, 2 * i + 1);
    }

    pub(crate) fn next_pass(
        &mut self,
        label: &Label,
        flops: f64,
    ) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        let i = self.entries.len() as u32;
        if i >= self.capacity {
            return None;
        }
        self.entries.push((label.clone(), flops, 0.0));
        Some(wgpu::ComputePassTimestampWrites {
            query_set: &self.queries,
            beginning_of_pass_write_index: Some(2 * i),
            end_of_pass_write_index: Some(2 * i + 1),
        })
    }

    pub(crate) fn resolve(&self, encoder: &mut wgpu::CommandEncoder) {
        let n = self.entries.len() as u32 * 2;
        if n == 0 {
            return;
        }
        encoder.resolve_query_set(&self.queries, 0..n, &self.resolve, 0);
        encoder.copy_buffer_to_buffer(&self.resolve, 0, &self.staging, 0, u64::from(n) * 8);
    }

    /// Reads the timings of the last submitted encoding (after it was submitted) and resets.
    pub fn finish(&mut self, engine: &Engine) -> Result<Vec<Timing>> {
        let n = self.entries.len() as u64 * 2;
        let entries = std::mem::take(&mut self.entries);
        if n == 0 {
            return Ok(Vec::new());
        }
        let bytes = engine.map_staging(&self.staging, n * 8)?;
        let stamps: Vec<u64> = bytemuck::pod_collect_to_vec(&bytes);
        Ok(entries
            .into_iter()
            .enumerate()
            .map(|(i, (label, flops, bytes))| Timing {
                label,
                nanos: stamps[2 * i + 1].saturating_sub(stamps[2 * i]) as f64
                    * f64::from(self.period_ns),
                flops,
                bytes,
            })
            .collect())
    }
}
