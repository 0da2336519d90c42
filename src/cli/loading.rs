//! What the command line says while a model loads: on a terminal, the load's step, the
//! pipelines built so far and the seconds spent, redrawn in place; on the first run with an
//! empty pipeline cache, one line saying why this run is slow and the next ones are not.

use std::io::{IsTerminal, Write};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dsup_wgpu::gpu::Engine;

const REDRAW: Duration = Duration::from_millis(250);

/// Runs `load` (which loads a model on `engine`), showing its progress on stderr.
pub fn with_progress<T>(engine: &Engine, weights: &Path, load: impl FnOnce() -> T) -> T {
    if engine.pipeline_cache_reused() == Some(false) {
        let dir = dsup_wgpu::gpu::default_cache_dir()
            .map_or_else(|| "the cache folder".into(), |d| d.display().to_string());
        eprintln!(
            "first run on this adapter: the driver compiles every kernel during this load and the first frame; later runs reuse the pipeline cache in {dir} and the driver's own"
        );
    }
    if !std::io::stderr().is_terminal() {
        return load();
    }
    let start = Instant::now();
    let done = AtomicBool::new(false);
    let name = weights.file_name().map_or_else(
        || weights.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let result = std::thread::scope(|s| {
        let display = s.spawn(|| {
            while !done.load(Ordering::Relaxed) {
                let progress = engine.load_progress();
                if let Some(step) = progress.step {
                    eprint!(
                        "\r\x1b[Kloading {name}: {}, {} pipelines, {:.0} s",
                        step.describe(),
                        progress.pipelines,
                        start.elapsed().as_secs_f64()
                    );
                    let _ = std::io::stderr().flush();
                }
                std::thread::park_timeout(REDRAW);
            }
        });
        let result = load();
        done.store(true, Ordering::Relaxed);
        display.thread().unpark();
        result
    });
    eprintln!(
        "\r\x1b[Kloaded {name} in {:.1} s ({} pipelines)",
        start.elapsed().as_secs_f64(),
        engine.pipeline_count()
    );
    result
}
