//! Intermediates that share storage when their lifetimes do not overlap.
//!
//! A plan's buffers are requested twice by the same code. The first pass only records each
//! request (size and lifetime) and hands out shape-only placeholders; [`TensorAllocator::pack`]
//! then assigns every request to a shared buffer that no request with an overlapping lifetime
//! uses, largest first; the second pass hands out views of those buffers in the same order.
//! Lifetimes are sets of the plan's steps (a tensor may be dead between two uses, as scratch
//! reused by two stages is), so sharing follows liveness rather than a fixed grouping.
//!
//! Tensors sharing a buffer share its texture mirror too. A dispatch writing the buffer through
//! any of them makes the mirror stale, so a later reader refreshes it before reading.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor};

/// The steps of a plan during which a tensor holds data that a later step (or the host) reads:
/// a bit set over up to 32 steps.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Lifetime(u32);

impl Lifetime {
    /// Live throughout: never shares its buffer.
    pub const ALWAYS: Self = Self(u32::MAX);

    /// Live during `step` only.
    pub const fn step(step: u32) -> Self {
        Self(1 << step)
    }

    /// Live from `first` through `last`.
    pub const fn steps(first: u32, last: u32) -> Self {
        Self((u32::MAX >> (31 - last)) & (u32::MAX << first))
    }

    /// Live during both.
    pub const fn and(self, other: Self) -> Self {
        Self(self.0 | other.0)
    }

    fn overlaps(self, other: Self) -> bool {
        self.0 & other.0 != 0
    }
}

#[derive(Debug)]
struct Request {
    label: String,
    bytes: u64,
    lifetime: Lifetime,
}

enum Mode {
    Recording,
    Handing {
        /// A shared buffer per slot, and each request's slot.
        slots: Vec<GpuTensor>,
        slot_of: Vec<usize>,
    },
}

/// Hands out a plan's intermediate tensors; see the module notes for the two passes.
pub struct TensorAllocator<'e> {
    engine: &'e Engine,
    lifetime: Lifetime,
    requests: Vec<Request>,
    next: usize,
    mode: Mode,
}

impl<'e> TensorAllocator<'e> {
    /// The recording pass: no GPU memory is allocated.
    pub fn recording(engine: &'e Engine) -> Self {
        Self {
            engine,
            lifetime: Lifetime::ALWAYS,
            requests: Vec::new(),
            next: 0,
            mode: Mode::Recording,
        }
    }

    pub fn engine(&self) -> &'e Engine {
        self.engine
    }

    pub fn lifetime(&self) -> Lifetime {
        self.lifetime
    }

    /// The lifetime of the tensors requested from now on.
    pub fn live(&mut self, lifetime: Lifetime) -> &mut Self {
        self.lifetime = lifetime;
        self
    }

    /// A `shape` tensor: a placeholder while recording, a view of its shared buffer after
    /// [`TensorAllocator::pack`].
    pub fn tensor(&mut self, label: &str, shape: &[usize]) -> Result<GpuTensor> {
        let bytes = (shape.iter().product::<usize>().max(1) * 4).next_multiple_of(16) as u64;
        match &self.mode {
            Mode::Recording => {
                self.requests.push(Request {
                    label: label.to_string(),
                    bytes,
                    lifetime: self.lifetime,
                });
                Ok(GpuTensor {
                    buffer: self.engine.unused_storage().buffer,
                    shape: shape.to_vec(),
                    mirror: Arc::default(),
                    texture_only: false,
                })
            }
            Mode::Handing { slots, slot_of } => {
                let i = self.next;
                let matches = self
                    .requests
                    .get(i)
                    .is_some_and(|r| r.label == label && r.bytes == bytes);
                if !matches {
                    return Err(Error::shape(
                        label,
                        format!(
                            "request {i} differs between the recording and the allocating pass"
                        ),
                    ));
                }
                self.next += 1;
                let slot = &slots[slot_of[i]];
                Ok(GpuTensor {
                    buffer: slot.buffer.clone(),
                    shape: shape.to_vec(),
                    mirror: slot.mirror.clone(),
                    texture_only: false,
                })
            }
        }
    }

    /// Ends the recording pass: creates the shared buffers and rewinds, so the same requests
    /// can be made again.
    pub fn pack(self) -> Result<Self> {
        if !matches!(self.mode, Mode::Recording) {
            return Err(Error::shape("tensor allocator", "packed twice"));
        }
        let (sizes, slot_of) = assign(&self.requests);
        let slots = sizes
            .iter()
            .enumerate()
            .map(|(s, &bytes)| {
                let label = self
                    .requests
                    .iter()
                    .zip(&slot_of)
                    .filter(|(_, &at)| at == s)
                    .map(|(r, _)| r.label.as_str())
                    .collect::<Vec<_>>()
                    .join(" | ");
                self.engine.tensor(&label, &[(bytes / 4) as usize])
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            mode: Mode::Handing { slots, slot_of },
            next: 0,
            lifetime: Lifetime::ALWAYS,
            ..self
        })
    }

    /// Bytes the requests would take each in its own buffer, and in the shared ones.
    pub fn footprint(&self) -> (u64, u64) {
        let separate = self.requests.iter().map(|r| r.bytes).sum();
        let (sizes, _) = assign(&self.requests);
        (separate, sizes.iter().sum())
    }
}

/// Slot sizes and each request's slot. Largest requests first, each into the smallest slot that
/// holds it among those whose tenants are all dead while it lives; failing that, the largest
/// such slot grows; failing that, a new slot.
fn assign(requests: &[Request]) -> (Vec<u64>, Vec<usize>) {
    let mut order: Vec<usize> = (0..requests.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(requests[i].bytes));
    let mut sizes: Vec<u64> = Vec::new();
    let mut tenants: Vec<Lifetime> = Vec::new();
    let mut slot_of = vec![0; requests.len()];
    for i in order {
        let r = &requests[i];
        let free: Vec<usize> = (0..sizes.len())
            .filter(|&s| !tenants[s].overlaps(r.lifetime))
            .collect();
        let fitting = free
            .iter()
            .copied()
            .filter(|&s| sizes[s] >= r.bytes)
            .min_by_key(|&s| sizes[s]);
        let slot = match fitting.or_else(|| free.iter().copied().max_by_key(|&s| sizes[s])) {
            Some(s) => s,
            None => {
                sizes.push(0);
                tenants.push(Lifetime(0));
                sizes.len() - 1
            }
        };
        sizes[slot] = sizes[slot].max(r.bytes);
        tenants[slot] = tenants[slot].and(r.lifetime);
        slot_of[i] = slot;
    }
    (sizes, slot_of)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(bytes: u64, lifetime: Lifetime) -> Request {
        Request {
            label: String::new(),
            bytes,
            lifetime,
        }
    }

    #[test]
    fn lifetimes_are_step_sets() {
        assert_eq!(Lifetime::steps(1, 3), Lifetime(0b1110));
        assert_eq!(Lifetime::steps(0, 31), Lifetime::ALWAYS);
        assert!(!Lifetime::step(0)
            .and(Lifetime::step(2))
            .overlaps(Lifetime::step(1)));
        assert!(Lifetime::steps(0, 2).overlaps(Lifetime::step(2)));
    }

    #[test]
    fn only_disjoint_lifetimes_share() {
        let requests = [
            req(100, Lifetime::step(0)),
            req(60, Lifetime::step(1)),
            req(50, Lifetime::steps(0, 1)),
            req(40, Lifetime::step(1)),
            req(30, Lifetime::ALWAYS),
            req(20, Lifetime::step(0)),
        ];
        let (sizes, slot_of) = assign(&requests);
        for (i, a) in requests.iter().enumerate() {
            for (j, b) in requests.iter().enumerate() {
                if i != j && slot_of[i] == slot_of[j] {
                    assert!(!a.lifetime.overlaps(b.lifetime), "{i} and {j} share");
                }
            }
            assert!(sizes[slot_of[i]] >= a.bytes);
        }
        // 60 moves into 100's buffer, 20 into 40's; 50 (live in both steps) and the always-live
        // 30 get their own.
        assert_eq!(slot_of[0], slot_of[1]);
        assert_eq!(slot_of[3], slot_of[5]);
        assert_eq!(sizes.iter().sum::<u64>(), 100 + 50 + 40 + 30);
    }
}
