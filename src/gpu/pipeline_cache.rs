//! The driver's pipeline cache, kept on disk between runs where wgpu supports it (Vulkan).
//!
//! wgpu stamps the data with the adapter and driver it came from and checks the stamp when it is
//! loaded; with `fallback` set, stale or foreign data yields an empty cache instead of an error.

use std::path::PathBuf;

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

/// A driver's pipeline cache larger than this is not loaded.
#[cfg(not(target_arch = "wasm32"))]
const MAX_CACHE_BYTES: u64 = 1 << 30;

#[derive(Debug)]
pub(crate) struct DiskCache {
    pub cache: wgpu::PipelineCache,
    path: PathBuf,
    /// Whether an earlier run's data was there to load (wgpu may still have refused it as
    /// stale, then starting empty).
    pub reused: bool,
}

impl DiskCache {
    /// `None` when the device has no PIPELINE_CACHE feature or wgpu has no cache key for the
    /// backend.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn open(
        device: &wgpu::Device,
        info: &wgpu::AdapterInfo,
        dir: &std::path::Path,
    ) -> Option<Self> {
        if !device.features().contains(wgpu::Features::PIPELINE_CACHE) {
            return None;
        }
        let path = dir.join(wgpu::util::pipeline_cache_key(info)?);
        // Anything but a readable regular file of sane size is treated as no cache.
        let data = crate::files::read_regular(&path, MAX_CACHE_BYTES).ok();
        // SAFETY: the bytes come from `PipelineCache::get_data` in an earlier run (or are
        // rejected by wgpu's header check, falling back to an empty cache).
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("dsup-wgpu"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        Some(Self {
            cache,
            path,
            reused: data.is_some(),
        })
    }

    /// Writes the cache under a fresh temporary name next to its final one, then renames it
    /// into place: a crash never leaves a torn file, and processes saving at once each put a
    /// whole cache there. Returns the path and the bytes written.
    pub fn save(&self) -> crate::error::Result<Option<(PathBuf, usize)>> {
        let Some(data) = self.cache.get_data() else {
            return Ok(None);
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| crate::error::Error::File {
                path: dir.to_path_buf(),
                detail: format!("cannot create the pipeline cache folder: {e}"),
            })?;
        }
        crate::files::write_atomically(&self.path, &data)?;
        Ok(Some((self.path.clone(), data.len())))
    }
}
