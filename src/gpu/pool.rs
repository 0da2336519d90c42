//! Reuse of transient buffers (readback staging). Creating and first binding a buffer is costly
//! on every backend, and debug or test code reads back often; model intermediates do not come
//! from here, they are allocated once when a plan is built.

use std::sync::Mutex;

/// Free buffers by usage, reused when at least as large as asked (sizes are rounded up to a
/// power of two so a few classes cover every request).
#[derive(Default)]
pub struct BufferPool {
    free: Mutex<Vec<wgpu::Buffer>>,
}

/// Free buffers kept per pool; beyond this, returned buffers are dropped.
const MAX_FREE: usize = 16;

impl BufferPool {
    /// A buffer with exactly `usage` and at least `size` bytes (the next power of two, 256 at
    /// least): a free one of that class if the pool has it, else a new one.
    pub fn take(
        &self,
        device: &wgpu::Device,
        usage: wgpu::BufferUsages,
        size: u64,
    ) -> wgpu::Buffer {
        let class = size.max(256).next_power_of_two();
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(i) = free
            .iter()
            .position(|b| b.usage() == usage && b.size() == class)
        {
            return free.swap_remove(i);
        }
        drop(free);
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("pooled"),
            size: class,
            usage,
            mapped_at_creation: false,
        })
    }

    /// Returns a buffer from [`BufferPool::take`] for reuse; dropped instead when the pool
    /// already keeps its maximum of free buffers.
    pub fn give_back(&self, buffer: wgpu::Buffer) {
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        if free.len() < MAX_FREE {
            free.push(buffer);
        }
    }

    /// Free buffers the pool holds now.
    pub fn len(&self) -> usize {
        self.free.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Whether the pool holds no free buffer.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
