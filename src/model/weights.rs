//! Strict reading of a memory-mapped safetensors weight file.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor, Precision};

/// Takes tensors from a weight file and puts them on the GPU: GEMM, convolution and attention
/// operands as frozen textures in `precision`, everything else (norms, biases, tables) as f32.
#[derive(Copy, Clone)]
pub struct Loader<'a> {
    /// The device the tensors are uploaded to.
    pub engine: &'a Engine,
    /// The file the tensors are taken from.
    pub file: &'a WeightFile,
    /// Storage precision of the texture operands; f32 tensors ignore it.
    pub precision: Precision,
}

impl Loader<'_> {
    /// The f32 data of `name`, which must have exactly `shape`.
    pub fn take(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        self.file.take(name, shape)
    }

    /// An operand read only through textures (a weight matrix or kernel).
    pub fn weights(&self, label: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        self.engine
            .upload_weights(label, data, shape, self.precision)
    }

    /// A small f32 tensor read from storage (a bias, a norm parameter).
    pub fn f32(&self, label: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        self.engine.upload_f32(label, data, shape)
    }
}

/// The tensors of one file, checked by name, shape and dtype as they are taken. Afterwards
/// [`WeightFile::unused`] lists what nobody asked for.
pub struct WeightFile {
    path: PathBuf,
    // Field order matters: `tensors` borrows from `_bytes`.
    tensors: SafeTensors<'static>,
    metadata: Option<std::collections::HashMap<String, String>>,
    taken: Mutex<BTreeSet<String>>,
    _bytes: Bytes,
}

/// Where the file's bytes live.
enum Bytes {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl Bytes {
    fn as_slice(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

/// The first key the header's JSON object holds twice, if any. serde keeps the last of
/// duplicates silently, so they are looked for in the raw header, which `read_metadata` has
/// already checked for length and syntax.
fn duplicate_key(file: &[u8]) -> Option<String> {
    use serde::de::{Deserializer, IgnoredAny, MapAccess, Visitor};

    struct FirstDuplicate;
    impl<'de> Visitor<'de> for FirstDuplicate {
        type Value = Option<String>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a JSON object")
        }
        fn visit_map<A: MapAccess<'de>>(
            self,
            mut map: A,
        ) -> std::result::Result<Self::Value, A::Error> {
            let mut seen = std::collections::HashSet::new();
            while let Some(key) = map.next_key::<String>()? {
                map.next_value::<IgnoredAny>()?;
                if !seen.insert(key.clone()) {
                    return Ok(Some(key));
                }
            }
            Ok(None)
        }
    }

    let length = u64::from_le_bytes(file.get(..8)?.try_into().ok()?);
    let header = file.get(8..8usize.checked_add(usize::try_from(length).ok()?)?)?;
    let mut json = serde_json::Deserializer::from_slice(header);
    json.deserialize_map(FirstDuplicate).ok().flatten()
}

impl WeightFile {
    /// Maps the safetensors file at `path` (a regular file).
    pub fn open(path: &Path) -> Result<Self> {
        let err = |detail: String| Error::Weights {
            path: path.to_path_buf(),
            detail,
        };
        let file = crate::files::open_regular(path, err)?;
        // SAFETY: the map is read-only and lives as long as the views into it (it is dropped
        // after `tensors`); a file truncated underneath us is the usual mmap caveat.
        let map =
            unsafe { memmap2::Mmap::map(&file) }.map_err(|e| err(format!("cannot map: {e}")))?;
        Self::parse(path, Bytes::Mapped(map))
    }

    /// A safetensors file already in memory; `name` stands for its path in errors.
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Self> {
        Self::parse(Path::new(name), Bytes::Owned(bytes))
    }

    fn parse(path: &Path, bytes: Bytes) -> Result<Self> {
        let err = |detail: String| Error::Weights {
            path: path.to_path_buf(),
            detail,
        };
        let slice = bytes.as_slice();
        // SAFETY: the bytes (a map or a vector, neither moved nor resized afterwards) live in
        // `_bytes` as long as the views into them, which are dropped first.
        let view: &'static [u8] =
            unsafe { std::slice::from_raw_parts(slice.as_ptr(), slice.len()) };
        let (_, header) = SafeTensors::read_metadata(view)
            .map_err(|e| err(format!("not a valid safetensors file: {e}")))?;
        if let Some(name) = duplicate_key(view) {
            return Err(err(format!(
                "the header names the tensor '{name}' twice (which one is meant is ambiguous)"
            )));
        }
        let metadata = header.metadata().clone();
        let tensors = SafeTensors::deserialize(view)
            .map_err(|e| err(format!("not a valid safetensors file: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
            metadata,
            taken: Mutex::new(BTreeSet::new()),
            _bytes: bytes,
        })
    }

    /// [`crate::files::content_hash`] of the whole file: which weights made a plan.
    pub fn content_hash(&self) -> u64 {
        crate::files::content_hash(self._bytes.as_slice())
    }

    /// The path the file was opened from (for [`WeightFile::from_bytes`], the name given).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The value of `key` in the header's `__metadata__`, if the file has one.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.metadata.as_ref()?.get(key).map(String::as_str)
    }

    /// Every tensor name in the file, in no particular order.
    pub fn names(&self) -> Vec<String> {
        self.tensors
            .names()
            .into_iter()
            .map(str::to_string)
            .collect()
    }

    /// The value of `name` when it is an int64 scalar (a BatchNorm's `num_batches_tracked`);
    /// it is not marked as taken.
    pub fn int64_scalar(&self, name: &str) -> Option<i64> {
        let view = self.tensors.tensor(name).ok()?;
        if view.dtype() != Dtype::I64 || view.shape().iter().product::<usize>() != 1 {
            return None;
        }
        Some(i64::from_le_bytes(view.data().get(..8)?.try_into().ok()?))
    }

    /// Whether the file holds a tensor called `name`; it is not marked as taken.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.tensor(name).is_ok()
    }

    /// The shape of `name`, or an error naming it.
    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        let view = self.tensors.tensor(name).map_err(|_| self.missing(name))?;
        Ok(view.shape().to_vec())
    }

    /// The f32 data of `name`, which must have exactly `shape`.
    pub fn take(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let view = self.tensors.tensor(name).map_err(|_| self.missing(name))?;
        if view.dtype() != Dtype::F32 {
            return Err(Error::Tensor {
                name: name.to_string(),
                detail: format!(
                    "{}: dtype {:?}, expected F32",
                    self.path.display(),
                    view.dtype()
                ),
            });
        }
        if view.shape() != shape {
            return Err(Error::Tensor {
                name: name.to_string(),
                detail: format!(
                    "{}: shape {:?}, expected {shape:?}",
                    self.path.display(),
                    view.shape()
                ),
            });
        }
        self.taken
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(name.to_string());
        let data: Vec<f32> = bytemuck::pod_collect_to_vec(view.data());
        if let Some((i, v)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::Tensor {
                name: name.to_string(),
                detail: format!(
                    "{}: element {i} is {v}; weights must be finite",
                    self.path.display()
                ),
            });
        }
        Ok(data)
    }

    /// Names present in the file that were never taken.
    pub fn unused(&self) -> Vec<String> {
        let taken = self.taken.lock().unwrap_or_else(|p| p.into_inner());
        self.names()
            .into_iter()
            .filter(|n| !taken.contains(n))
            .collect()
    }

    fn missing(&self, name: &str) -> Error {
        Error::Tensor {
            name: name.to_string(),
            detail: format!("missing from {}", self.path.display()),
        }
    }
}
