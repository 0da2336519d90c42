//! GPU buffers with a shape, uploads and blocking readback.

use crate::error::{Error, Result};
use crate::gpu::Engine;

/// A storage buffer holding `shape.iter().product()` 32-bit elements (f32 unless a kernel says
/// otherwise), row-major.
#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub(crate) buffer: wgpu::Buffer,
    pub(crate) shape: Vec<usize>,
}

const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_DST)
    .union(wgpu::BufferUsages::COPY_SRC);

impl GpuTensor {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    pub fn size_bytes(&self) -> u64 {
        self.buffer.size()
    }

    /// Wraps a buffer the application owns (it needs STORAGE usage and room for `shape`).
    pub fn from_buffer(buffer: wgpu::Buffer, shape: &[usize]) -> Result<Self> {
        let needed = (shape.iter().product::<usize>() * 4) as u64;
        if buffer.size() < needed || !buffer.usage().contains(wgpu::BufferUsages::STORAGE) {
            return Err(Error::shape(
                "application buffer",
                format!(
                    "needs STORAGE usage and {needed} bytes for shape {shape:?}; has {} bytes, {:?}",
                    buffer.size(),
                    buffer.usage()
                ),
            ));
        }
        Ok(Self {
            buffer,
            shape: shape.to_vec(),
        })
    }
}

impl Engine {
    /// An uninitialised (zeroed by wgpu) tensor.
    pub fn tensor(&self, label: &str, shape: &[usize]) -> Result<GpuTensor> {
        let elems: usize = shape.iter().product();
        let bytes = (elems.max(1) * 4).next_multiple_of(16) as u64;
        if bytes > self.limits().max_buffer_size {
            return Err(Error::shape(
                label,
                format!(
                    "{bytes} bytes exceed the adapter's max_buffer_size {}",
                    self.limits().max_buffer_size
                ),
            ));
        }
        let buffer = self.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes,
            usage: STORAGE,
            mapped_at_creation: false,
        });
        Ok(GpuTensor {
            buffer,
            shape: shape.to_vec(),
        })
    }

    pub fn upload_f32(&self, label: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        self.upload_words(label, bytemuck::cast_slice(data), shape)
    }

    pub fn upload_u32(&self, label: &str, data: &[u32], shape: &[usize]) -> Result<GpuTensor> {
        self.upload_words(label, bytemuck::cast_slice(data), shape)
    }

    fn upload_words(&self, label: &str, bytes: &[u8], shape: &[usize]) -> Result<GpuTensor> {
        let elems: usize = shape.iter().product();
        if bytes.len() != elems * 4 {
            return Err(Error::shape(
                label,
                format!("{} elements given for shape {shape:?}", bytes.len() / 4),
            ));
        }
        let t = self.tensor(label, shape)?;
        self.write(&t, 0, bytes);
        Ok(t)
    }

    /// Queues a write of `bytes` at byte `offset`; it lands before the next submit.
    pub fn write(&self, t: &GpuTensor, offset: u64, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        // wgpu requires 4-byte multiples; callers pass 32-bit words, images are padded.
        self.queue().write_buffer(&t.buffer, offset, bytes);
    }

    pub fn read_f32(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        let bytes = self.read_bytes(&t.buffer, 0, (t.len() * 4) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    pub fn read_u32(&self, t: &GpuTensor) -> Result<Vec<u32>> {
        let bytes = self.read_bytes(&t.buffer, 0, (t.len() * 4) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// Copies `size` bytes at `offset` of `buffer` into a staging buffer and waits for them.
    pub fn read_bytes(&self, buffer: &wgpu::Buffer, offset: u64, size: u64) -> Result<Vec<u8>> {
        if size == 0 {
            return Ok(Vec::new());
        }
        let padded = size.next_multiple_of(4);
        let usage = wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST;
        let staging = self.pool().take(self.device(), usage, padded);
        let mut encoder = self.device().create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(buffer, offset, &staging, 0, padded);
        self.queue().submit([encoder.finish()]);
        let result = self.map_staging(&staging, padded);
        self.pool().give_back(staging);
        let mut out = result?;
        out.truncate(size as usize);
        Ok(out)
    }

    pub(crate) fn staging(&self, size: u64) -> wgpu::Buffer {
        self.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Maps a staging buffer whose copy was already submitted and returns its first `size` bytes.
    pub(crate) fn map_staging(&self, staging: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        let slice = staging.slice(..size);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device()
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| Error::Readback(e.to_string()))?
            .map_err(|e| Error::Readback(e.to_string()))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| Error::Readback(e.to_string()))?
            .to_vec();
        staging.unmap();
        Ok(data)
    }
}
