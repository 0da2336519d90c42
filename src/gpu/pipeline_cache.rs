//! The driver's pipeline cache, kept on disk between runs where wgpu supports it (Vulkan).
//!
//! wgpu stamps the data with the adapter and driver it came from and checks the stamp when it is
//! loaded; with `fallback` set, stale or foreign data yields an empty cache instead of an error.

use std::path::{Path, PathBuf};

/// Where caches go unless the caller names a folder: `$DSUP_WGPU_CACHE_DIR`, else
/// `$XDG_CACHE_HOME/dsup-wgpu`, else `$HOME/.cache/dsup-wgpu`.
pub fn default_cache_dir() -> Option<PathBuf> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    var("DSUP_WGPU_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("dsup-wgpu")))
        .or_else(|| var("HOME").map(|h| h.join(".cache").join("dsup-wgpu")))
}

#[derive(Debug)]
pub(crate) struct DiskCache {
    pub cache: wgpu::PipelineCache,
    path: PathBuf,
}

impl DiskCache {
    /// `None` when the device has no PIPELINE_CACHE feature or wgpu has no cache key for the
    /// backend.
    pub fn open(device: &wgpu::Device, info: &wgpu::AdapterInfo, dir: &Path) -> Option<Self> {
        if !device.features().contains(wgpu::Features::PIPELINE_CACHE) {
            return None;
        }
        let path = dir.join(wgpu::util::pipeline_cache_key(info)?);
        let data = std::fs::read(&path).ok();
        // SAFETY: the bytes come from `PipelineCache::get_data` in an earlier run (or are
        // rejected by wgpu's header check, falling back to an empty cache).
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("dsup-wgpu"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        Some(Self { cache, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes the cache next to its final name, then renames it into place, so a crash never
    /// leaves a torn file. Returns the path and the bytes written.
    pub fn save(&self) -> std::io::Result<Option<(PathBuf, usize)>> {
        let Some(data) = self.cache.get_data() else {
            return Ok(None);
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let tmp = self.path.with_extension("tmp");
        std::fs::write(&tmp, &data)?;
        std::fs::rename(&tmp, &self.path)?;
        Ok(Some((self.path.clone(), data.len())))
    }
}
