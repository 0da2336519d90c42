//! Allocation, uploads (storage and frozen weight textures), blocking and asynchronous readback.

use crate::error::{Error, Result};
use crate::gpu::tensor::{extent_bytes, Storage, MIRROR_WIDTH, STORAGE};
use crate::gpu::{Engine, GpuTensor, MapState, Precision};

impl Engine {
    /// A storage buffer of `bytes` (tensor usage), counted in [`Engine::bytes_allocated`].
    pub(crate) fn storage_buffer(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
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
        self.count_allocation(bytes);
        Ok(buffer)
    }

    /// A tensor with its own zeroed buffer.
    pub fn tensor(&self, label: &str, shape: &[usize]) -> Result<GpuTensor> {
        let buffer = self.storage_buffer(label, extent_bytes(shape))?;
        Ok(GpuTensor::placed(label, shape, Storage::new(Some(buffer))))
    }

    /// Uploads weights read only through textures: a frozen mirror in `precision`, and no
    /// buffer.
    pub fn upload_weights(
        &self,
        label: &str,
        data: &[f32],
        shape: &[usize],
        precision: Precision,
    ) -> Result<GpuTensor> {
        let elems: usize = shape.iter().product();
        if data.len() != elems {
            return Err(Error::shape(
                label,
                format!("{} elements given for shape {shape:?}", data.len()),
            ));
        }
        let t = GpuTensor::placed(label, shape, Storage::new(None));
        let mirror = self.new_mirror(label, &t, precision, false)?;
        let size = mirror.texture.size();
        let texels = (size.width * size.height) as usize;
        let (bytes, texel_bytes) = match precision {
            Precision::F32 => {
                let mut padded = data.to_vec();
                padded.resize(texels * 4, 0.0);
                (bytemuck::cast_slice::<f32, u8>(&padded).to_vec(), 16)
            }
            Precision::F16 | Precision::F16Arithmetic => {
                let mut padded: Vec<half::f16> =
                    data.iter().map(|&v| half::f16::from_f32(v)).collect();
                padded.resize(texels * 4, half::f16::ZERO);
                (bytemuck::cast_slice::<half::f16, u8>(&padded).to_vec(), 8)
            }
        };
        self.queue().write_texture(
            mirror.texture.as_image_copy(),
            &bytes,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(MIRROR_WIDTH * texel_bytes),
                rows_per_image: Some(size.height),
            },
            size,
        );
        let storage = t.storage()?;
        // The tensor is not shared yet, so nothing else can have set the mirror.
        let _ = storage.mirror.set(mirror);
        Ok(t)
    }

    /// A new tensor of `shape` holding `data` (which must have exactly its element count); the
    /// write lands before the next submit.
    pub fn upload_f32(&self, label: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        self.upload_words(label, bytemuck::cast_slice(data), shape)
    }

    /// As [`Engine::upload_f32`], for `u32` data (indices, packed words).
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
        self.write(&t, 0, bytes)?;
        Ok(t)
    }

    /// Queues a write of `bytes` at byte `offset`; it lands before the next submit.
    pub fn write(&self, t: &GpuTensor, offset: u64, bytes: &[u8]) -> Result<()> {
        if bytes.is_empty() {
            return Ok(());
        }
        // wgpu requires 4-byte multiples; callers pass 32-bit words, images are padded.
        self.queue().write_buffer(t.buffer()?, offset, bytes);
        Ok(())
    }

    /// Copies the tensor's elements back to the host, waiting for the GPU; fails for weights
    /// that exist only as a texture.
    pub fn read_f32(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        let bytes = self.read_bytes(t.buffer()?, 0, (t.len() * 4) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// As [`Engine::read_f32`], for tensors of `u32` elements.
    pub fn read_u32(&self, t: &GpuTensor) -> Result<Vec<u32>> {
        let bytes = self.read_bytes(t.buffer()?, 0, (t.len() * 4) as u64)?;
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
        self.count_allocation(size);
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

impl Engine {
    /// As [`Engine::read_f32`] without blocking: resolves when the copy's map lands. In a
    /// browser the map lands by itself; on native backends something must poll the device
    /// (`device.poll`) for it, as for every wgpu map.
    pub async fn read_f32_async(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        Ok(bytemuck::pod_collect_to_vec(&self.read_async(t).await?))
    }

    /// As [`Engine::read_f32_async`], for tensors of `u32` elements.
    pub async fn read_u32_async(&self, t: &GpuTensor) -> Result<Vec<u32>> {
        Ok(bytemuck::pod_collect_to_vec(&self.read_async(t).await?))
    }

    async fn read_async(&self, t: &GpuTensor) -> Result<Vec<u8>> {
        let size = (t.len() * 4) as u64;
        if size == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some("async readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.device().create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(t.buffer()?, 0, &staging, 0, size);
        self.queue().submit([encoder.finish()]);
        let state = MapState::start(&staging.slice(..));
        let _ = self.device().poll(wgpu::PollType::Poll);
        state.landed().await.map_err(Error::Readback)?;
        let data = staging
            .slice(..)
            .get_mapped_range()
            .map_err(|e| Error::Readback(e.to_string()))?
            .to_vec();
        staging.unmap();
        Ok(data)
    }
}
