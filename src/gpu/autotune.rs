//! Kernel choices measured on the user's adapter: a table from a problem's shape to the
//! candidate that ran fastest there, kept on disk per adapter, driver and tuning next to the
//! pipeline cache, so that only the first load on an adapter pays for the measurements.
//!
//! The table knows shapes and choices, not kernels: a kernel's wrapper asks it for its shape
//! ([`TuneTable::choice`]), which records the shapes it has no answer for; the kernels' tuner
//! (`kernels::tune`) times candidates for those and stores the winners.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gpu::{lock, Tuning};

/// When an engine measures kernel choices.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub enum AutotuneMode {
    /// Never: the built-in rules choose every tile (the library's default).
    #[default]
    Off,
    /// Use the choices a table on disk already holds; measure nothing.
    Reuse,
    /// Measure every shape the table has no choice for while a model loads, then keep the
    /// table on disk (what `dsup-wgpu` does on a hardware GPU).
    Measure,
}

impl AutotuneMode {
    /// `Measure` on hardware GPUs, `Reuse` on software adapters, whose measurements take
    /// minutes at full size (`dsup-wgpu tune` measures there on request).
    pub fn for_adapter(software: bool) -> Self {
        if software {
            Self::Reuse
        } else {
            Self::Measure
        }
    }
}

/// A GEMM's shape as the tuner sees it: rows per problem rounded up to a power of two (products
/// over 1025 and 1024 rows want the same tiles), the exact width and depth, the batch and B's
/// layout.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct GemmShape {
    /// Rows of each problem (C's M), exact: the measurements run at this size.
    pub m: usize,
    /// Columns of C.
    pub n: usize,
    /// Depth of the product.
    pub k: usize,
    /// Independent problems.
    pub batch: usize,
    /// B is `[K, N]` (otherwise `[N, K]`).
    pub row_major_b: bool,
}

impl GemmShape {
    /// The table's key for this shape.
    pub fn key(&self) -> String {
        format!(
            "gemm m{} n{} k{} batch{} b-{}",
            self.m.next_power_of_two(),
            self.n,
            self.k,
            self.batch,
            if self.row_major_b { "kn" } else { "nk" }
        )
    }
}

/// An attention's shape: queries and keys per problem rounded up to a power of two, heads,
/// head width and batch.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct AttentionShape {
    /// Queries per problem, exact (the measurements run at this size).
    pub nq: usize,
    /// Keys per problem, exact.
    pub nk: usize,
    /// Heads.
    pub heads: usize,
    /// Channels per head.
    pub head_dim: usize,
    /// Independent problems.
    pub batch: usize,
}

impl AttentionShape {
    fn key(&self) -> String {
        format!(
            "q{} k{} heads{}x{} batch{}",
            self.nq.next_power_of_two(),
            self.nk.next_power_of_two(),
            self.heads,
            self.head_dim,
            self.batch
        )
    }
}

/// A shape some kernel asks the table about.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum TuneShape {
    /// A GEMM's.
    Gemm(GemmShape),
    /// An attention's.
    Attention(AttentionShape),
    /// An attention backward's (its three passes).
    AttentionBackward(AttentionShape),
}

impl TuneShape {
    /// The table's key for this shape.
    pub fn key(&self) -> String {
        match self {
            Self::Gemm(g) => g.key(),
            Self::Attention(a) => format!("attention {}", a.key()),
            Self::AttentionBackward(a) => format!("attention backward {}", a.key()),
        }
    }
}

/// One choice, in the fields of the kernel's tiles: a GEMM's rows and columns per invocation and
/// invocations per workgroup along columns and rows (`kernels::matmul::Tiles`); an attention's
/// queries and keys per invocation and workgroup size, then 0 (`AttentionTiles`); an attention
/// backward's rows per invocation, then three 0s (`AttentionBackward::rows_per_invocation`).
pub type TileChoice = [u32; 4];

#[derive(Serialize, Deserialize)]
struct TableFile {
    /// What the measurements were made on; a table for anything else is not used.
    stamp: String,
    choices: BTreeMap<String, TileChoice>,
}

/// Measured choices for one adapter, driver and tuning.
#[derive(Debug)]
pub struct TuneTable {
    mode: AutotuneMode,
    path: Option<PathBuf>,
    stamp: String,
    choices: Mutex<BTreeMap<String, TileChoice>>,
    /// Shapes asked for and not in the table, by key: what the next measurement covers.
    missing: Mutex<BTreeMap<String, TuneShape>>,
    /// Each candidate's best time (ms) for the shapes measured by this process, by key.
    timings: Mutex<BTreeMap<String, Vec<(TileChoice, f64)>>>,
    /// Why measuring failed, for the shapes whose measurement did (the rules decide those).
    failures: Mutex<BTreeMap<String, String>>,
    measured: AtomicUsize,
}

/// A table on disk larger than this is not read.
const MAX_TABLE_BYTES: u64 = 4 << 20;

impl TuneTable {
    /// The table for the adapter `info` describes under `tuning`, read from `dir` where an
    /// earlier run left one (a missing, unreadable or foreign file is an empty table); `None`
    /// for `dir` keeps it in memory only.
    pub fn open(
        mode: AutotuneMode,
        dir: Option<&Path>,
        info: &wgpu::AdapterInfo,
        tuning: &Tuning,
    ) -> Self {
        let stamp = format!(
            "dsup-wgpu {} | {} | {:?} | {} {} | {:?}",
            env!("CARGO_PKG_VERSION"),
            info.name,
            info.backend,
            info.driver,
            info.driver_info,
            tuning
        );
        let path = dir.map(|d| {
            d.join(format!(
                "autotune-{:016x}.json",
                crate::files::content_hash(stamp.as_bytes())
            ))
        });
        let choices = path
            .as_deref()
            .and_then(|p| crate::files::read_regular(p, MAX_TABLE_BYTES).ok())
            .and_then(|bytes| serde_json::from_slice::<TableFile>(&bytes).ok())
            .filter(|t| t.stamp == stamp)
            .map(|t| t.choices)
            .unwrap_or_default();
        Self {
            mode,
            path,
            stamp,
            choices: Mutex::new(choices),
            missing: Mutex::new(BTreeMap::new()),
            timings: Mutex::new(BTreeMap::new()),
            failures: Mutex::new(BTreeMap::new()),
            measured: AtomicUsize::new(0),
        }
    }

    /// When this table measures.
    pub fn mode(&self) -> AutotuneMode {
        self.mode
    }

    /// Where the table is kept (`None`: in memory only).
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// The measured choice for `shape`, or `None` (and the shape is noted for measuring).
    pub fn choice(&self, shape: &TuneShape) -> Option<TileChoice> {
        let key = shape.key();
        let hit = lock(&self.choices).get(&key).copied();
        if hit.is_none() && self.mode == AutotuneMode::Measure {
            lock(&self.missing).entry(key).or_insert(*shape);
        }
        hit
    }

    /// Whether some shape was asked for, and had no choice, since the last
    /// [`TuneTable::take_missing`].
    pub fn has_missing(&self) -> bool {
        !lock(&self.missing).is_empty()
    }

    /// The shapes asked for since the last call that the table has no choice for.
    pub fn take_missing(&self) -> Vec<TuneShape> {
        std::mem::take(&mut *lock(&self.missing))
            .into_values()
            .collect()
    }

    /// Records the winner for `shape` and each candidate's time (ms) that decided it.
    pub fn set_choice(&self, shape: &TuneShape, tiles: TileChoice, times: Vec<(TileChoice, f64)>) {
        lock(&self.choices).insert(shape.key(), tiles);
        self.measured.fetch_add(times.len(), Ordering::Relaxed);
        lock(&self.timings).insert(shape.key(), times);
    }

    /// Records that measuring `shape` failed, and why.
    pub fn note_failure(&self, shape: &TuneShape, why: String) {
        lock(&self.failures).insert(shape.key(), why);
    }

    /// The shapes this process failed to measure, and why, by key.
    pub fn failures(&self) -> BTreeMap<String, String> {
        lock(&self.failures).clone()
    }

    /// Forgets every choice (the next load measures all its shapes again).
    pub fn clear(&self) {
        lock(&self.choices).clear();
    }

    /// The candidates' times (ms) of every shape this process measured, by key.
    pub fn timings(&self) -> BTreeMap<String, Vec<(TileChoice, f64)>> {
        lock(&self.timings).clone()
    }

    /// Candidates timed by this table since it was opened.
    pub fn candidates_measured(&self) -> usize {
        self.measured.load(Ordering::Relaxed)
    }

    /// Every choice, by key.
    pub fn choices(&self) -> BTreeMap<String, TileChoice> {
        lock(&self.choices).clone()
    }

    /// Writes the table where it is kept (through a temporary file renamed into place).
    pub fn save(&self) -> Result<Option<&Path>> {
        let Some(path) = self.path.as_deref() else {
            return Ok(None);
        };
        let file = TableFile {
            stamp: self.stamp.clone(),
            choices: self.choices(),
        };
        let json = serde_json::to_vec_pretty(&file).map_err(|e| Error::File {
            path: path.to_path_buf(),
            detail: format!("cannot encode the tuning table: {e}"),
        })?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::File {
                path: dir.to_path_buf(),
                detail: format!("cannot create the cache folder: {e}"),
            })?;
        }
        crate::files::write_atomically(path, &json)?;
        Ok(Some(path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_rows_and_keep_the_rest() {
        let shape = |m| GemmShape {
            m,
            n: 3072,
            k: 1024,
            batch: 1,
            row_major_b: true,
        };
        assert_eq!(shape(1025).key(), shape(2048).key());
        assert_ne!(shape(1024).key(), shape(1025).key());
        assert_ne!(
            shape(64).key(),
            GemmShape {
                row_major_b: false,
                ..shape(64)
            }
            .key()
        );
    }
}
