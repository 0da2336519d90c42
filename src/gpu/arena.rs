//! The memory planner: intermediates whose lifetimes do not overlap share a buffer, with the
//! lifetimes derived from the recorded dispatches.
//!
//! A plan asks the [`Arena`] for every intermediate tensor (no memory yet), builds all its
//! dispatches on them, and lists the work as a [`Schedule`]: the steps run once at load, then the
//! steps of one frame (which repeats), each step with the tensors it reads and writes (a
//! dispatch's bindings, or the host uploading inputs and reading results). From that schedule
//! each tensor gets its [`Liveness`]:
//!
//! - in each phase, from its first access to its last;
//! - throughout (`Always`) when a frame reads it before the frame writes it: the value is
//!   carried in from the load phase or the previous frame (the cached vocabulary branch).
//!
//! The packer then gives tensors with disjoint lifetimes one buffer (largest first, best fit;
//! a tensor no step touches gets none), and a check replays the schedule (load, then two
//! frames) over the packing: every read must see the tensor's own last write, not another
//! tenant's. The check runs on every plan and guards the packer; that the schedule lists every
//! access the frame makes is the plan's job (see `model::plan::build`).
//!
//! Tensors sharing a buffer share its texture mirror too. A dispatch writing the buffer through
//! any of them makes the mirror stale, so a later reader refreshes it before reading.

use std::collections::HashMap;

use crate::error::{Error, Result};
use crate::gpu::tensor::{Storage, TensorId};
use crate::gpu::{Dispatch, Engine, GpuTensor};

/// Hands out a plan's intermediates before any of them has memory.
#[derive(Default)]
pub struct Arena {
    requested: Vec<GpuTensor>,
    sizing_only: bool,
}

impl Arena {
    /// An arena with no tensors requested yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// An arena for recording a plan only to check it (a batch size against the adapter's
    /// limits): whoever draws from it allocates nothing else either.
    pub fn sizing_only() -> Self {
        Self {
            sizing_only: true,
            ..Self::default()
        }
    }

    /// Whether the plan drawing from this arena is one that runs (not [`Arena::sizing_only`]),
    /// so tensors made outside the arena may be allocated for it.
    pub fn allocates(&self) -> bool {
        !self.sizing_only
    }

    /// A `shape` tensor that gets memory in [`Arena::place`].
    pub fn tensor(&mut self, label: &str, shape: &[usize]) -> GpuTensor {
        let t = GpuTensor::unplaced(label, shape);
        self.requested.push(t.clone());
        t
    }

    /// Derives every tensor's lifetime from `schedule`, packs, checks the packing against the
    /// schedule and allocates the shared buffers.
    pub fn place(self, engine: &Engine, schedule: &Schedule) -> Result<MemoryPlan> {
        let live = schedule.liveness();
        let tensors = self
            .requested
            .iter()
            .map(|t| PlannedTensor {
                id: t.id(),
                label: t.label().to_string(),
                bytes: t.size_bytes(),
                live: live.get(&t.id()).cloned().unwrap_or_default(),
            })
            .collect();
        let plan = MemoryPlan::pack(tensors);
        plan.verify(schedule)?;
        let buffers = plan
            .buffer_bytes
            .iter()
            .enumerate()
            .map(|(b, &bytes)| {
                let label = plan
                    .tensors
                    .iter()
                    .zip(&plan.buffer_of)
                    .filter(|(t, &at)| at == b && t.live != Liveness::Never)
                    .map(|(t, _)| t.label.as_str())
                    .collect::<Vec<_>>()
                    .join(" | ");
                Ok(Storage::new(Some(engine.storage_buffer(&label, bytes)?)))
            })
            .collect::<Result<Vec<_>>>()?;
        for ((t, &b), planned) in self
            .requested
            .iter()
            .zip(&plan.buffer_of)
            .zip(&plan.tensors)
        {
            // A tensor no step touches (scratch a configuration leaves unused) gets no memory;
            // binding it would be an error naming it.
            if planned.live != Liveness::Never {
                t.place(buffers[b].clone())?;
            }
        }
        Ok(plan)
    }
}

/// One step of a schedule: what it reads and writes.
#[derive(Clone, Debug)]
pub struct Step {
    /// What the step is (a dispatch's label, or the host transfer), named in verification errors.
    pub label: String,
    /// Tensors whose contents the step reads.
    pub reads: Vec<TensorId>,
    /// Tensors the step writes.
    pub writes: Vec<TensorId>,
}

impl Step {
    /// The step a recorded dispatch makes: its label and the tensors its bindings read and
    /// write.
    pub fn of(d: &Dispatch) -> Self {
        Self {
            label: d.label().to_string(),
            reads: d.reads().map(GpuTensor::id).collect(),
            writes: d.writes().map(GpuTensor::id).collect(),
        }
    }

    /// The host writing `tensors` before the frame's first dispatch (uploads).
    pub fn host_writes(label: &str, tensors: &[&GpuTensor]) -> Self {
        Self {
            label: label.to_string(),
            reads: Vec::new(),
            writes: tensors.iter().map(|t| t.id()).collect(),
        }
    }

    /// The host reading `tensors` after the frame (readback, intermediates a caller may ask
    /// for).
    pub fn host_reads(label: &str, tensors: &[&GpuTensor]) -> Self {
        Self {
            label: label.to_string(),
            reads: tensors.iter().map(|t| t.id()).collect(),
            writes: Vec::new(),
        }
    }
}

/// The steps run once when the plan is built, then those of every frame.
#[derive(Clone, Debug, Default)]
pub struct Schedule {
    /// Steps run once, when the plan is built (the cached vocabulary branch).
    pub load: Vec<Step>,
    /// Steps of one frame, repeated for every frame after the load steps.
    pub frame: Vec<Step>,
}

/// When a tensor holds a value some later step reads: closed ranges of schedule positions
/// (load steps first, then one frame's), or always.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum Liveness {
    /// No step touches the tensor: it gets no memory.
    #[default]
    Never,
    /// Live over these closed `(first, last)` schedule positions, at most one per phase.
    Spans(Vec<(usize, usize)>),
    /// Carried across frames: live throughout, so it never shares its buffer with a tensor
    /// that is live at all.
    Always,
}

impl Liveness {
    /// Whether the two lifetimes share a schedule position, so the tensors cannot share a
    /// buffer; `Never` overlaps nothing and `Always` everything else.
    pub fn overlaps(&self, other: &Liveness) -> bool {
        match (self, other) {
            (Liveness::Never, _) | (_, Liveness::Never) => false,
            (Liveness::Always, _) | (_, Liveness::Always) => true,
            (Liveness::Spans(a), Liveness::Spans(b)) => a
                .iter()
                .any(|&(s, e)| b.iter().any(|&(t, f)| s <= f && t <= e)),
        }
    }

    fn with(self, span: (usize, usize)) -> Self {
        match self {
            Liveness::Never => Liveness::Spans(vec![span]),
            Liveness::Spans(mut v) => {
                v.push(span);
                Liveness::Spans(v)
            }
            Liveness::Always => Liveness::Always,
        }
    }
}

impl Schedule {
    /// Every accessed tensor's lifetime (see the module notes).
    pub fn liveness(&self) -> HashMap<TensorId, Liveness> {
        let mut live: HashMap<TensorId, Liveness> = HashMap::new();
        let phases = [(&self.load, 0, false), (&self.frame, self.load.len(), true)];
        for (steps, base, repeats) in phases {
            // First and last position, and whether the first access was a read.
            let mut seen: HashMap<TensorId, (usize, usize, bool)> = HashMap::new();
            let mut order = Vec::new();
            for (i, step) in steps.iter().enumerate() {
                let at = base + i;
                for (&id, read) in step
                    .reads
                    .iter()
                    .map(|id| (id, true))
                    .chain(step.writes.iter().map(|id| (id, false)))
                {
                    seen.entry(id).and_modify(|e| e.1 = at).or_insert_with(|| {
                        order.push(id);
                        (at, at, read)
                    });
                }
            }
            for id in order {
                let (first, last, read_first) = seen[&id];
                let entry = live.remove(&id).unwrap_or_default();
                let next = if repeats && read_first {
                    Liveness::Always
                } else {
                    entry.with((first, last))
                };
                live.insert(id, next);
            }
        }
        live
    }
}

/// A tensor as the planner sees it.
#[derive(Clone, Debug)]
pub struct PlannedTensor {
    /// The tensor the entry stands for.
    pub id: TensorId,
    /// The tensor's label, used in buffer labels and errors.
    pub label: String,
    /// Bytes the tensor needs in its buffer (its extent, rounded up to whole vec4s).
    pub bytes: u64,
    /// When the tensor holds a value, as derived from the schedule.
    pub live: Liveness,
}

/// The packing: each tensor's buffer and each buffer's size.
#[derive(Clone, Debug)]
pub struct MemoryPlan {
    /// The tensors, in the order the arena handed them out.
    pub tensors: Vec<PlannedTensor>,
    /// For each entry of `tensors`, the index of its buffer in `buffer_bytes` (meaningless for a
    /// tensor that is `Never` live).
    pub buffer_of: Vec<usize>,
    /// Size of each shared buffer in bytes: the largest of its tenants.
    pub buffer_bytes: Vec<u64>,
}

impl MemoryPlan {
    /// Largest tensors first, each into the smallest buffer that holds it among those whose
    /// tenants are all dead while it lives; failing that, the largest such buffer grows;
    /// failing that, a new buffer.
    pub fn pack(tensors: Vec<PlannedTensor>) -> Self {
        let mut order: Vec<usize> = (0..tensors.len())
            .filter(|&i| tensors[i].live != Liveness::Never)
            .collect();
        order.sort_by_key(|&i| std::cmp::Reverse(tensors[i].bytes));
        let mut sizes: Vec<u64> = Vec::new();
        let mut tenants: Vec<Vec<usize>> = Vec::new();
        let mut buffer_of = vec![0; tensors.len()];
        for i in order {
            let t = &tensors[i];
            let free: Vec<usize> = (0..sizes.len())
                .filter(|&b| {
                    tenants[b]
                        .iter()
                        .all(|&j| !tensors[j].live.overlaps(&t.live))
                })
                .collect();
            let fitting = free
                .iter()
                .copied()
                .filter(|&b| sizes[b] >= t.bytes)
                .min_by_key(|&b| sizes[b]);
            let b = match fitting.or_else(|| free.iter().copied().max_by_key(|&b| sizes[b])) {
                Some(b) => b,
                None => {
                    sizes.push(0);
                    tenants.push(Vec::new());
                    sizes.len() - 1
                }
            };
            sizes[b] = sizes[b].max(t.bytes);
            tenants[b].push(i);
            buffer_of[i] = b;
        }
        Self {
            tensors,
            buffer_of,
            buffer_bytes: sizes,
        }
    }

    /// The same tensors packed again after `edit` changed them (for tests of the check).
    pub fn repacked(&self, edit: impl FnOnce(&mut [PlannedTensor])) -> Self {
        let mut tensors = self.tensors.clone();
        edit(&mut tensors);
        Self::pack(tensors)
    }

    /// Bytes the tensors some step touches would take each in its own buffer, and as packed.
    pub fn footprint(&self) -> (u64, u64) {
        let used = self.tensors.iter().filter(|t| t.live != Liveness::Never);
        (used.map(|t| t.bytes).sum(), self.buffer_bytes.iter().sum())
    }

    /// Replays `schedule` (load, then two frames, so values carried between frames are
    /// checked too) and fails at the first read of a tensor whose buffer another tensor wrote
    /// after it.
    pub fn verify(&self, schedule: &Schedule) -> Result<()> {
        let at: HashMap<TensorId, usize> = self
            .tensors
            .iter()
            .enumerate()
            .map(|(i, t)| (t.id, i))
            .collect();
        let label = |id: TensorId| at.get(&id).map_or("?", |&i| self.tensors[i].label.as_str());
        let mut last_writer: Vec<Option<TensorId>> = vec![None; self.buffer_bytes.len()];
        let steps = schedule
            .load
            .iter()
            .chain(&schedule.frame)
            .chain(&schedule.frame);
        for step in steps {
            for id in &step.reads {
                let Some(&i) = at.get(id) else { continue };
                let b = self.buffer_of[i];
                if let Some(w) = last_writer[b].filter(|w| w != id) {
                    return Err(Error::shape(
                        "memory plan",
                        format!(
                            "'{}' reads '{}' after '{}' was written into the same buffer: a lifetime is too short",
                            step.label,
                            label(*id),
                            label(w)
                        ),
                    ));
                }
            }
            for id in &step.writes {
                if let Some(&i) = at.get(id) {
                    last_writer[self.buffer_of[i]] = Some(*id);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: usize) -> Vec<GpuTensor> {
        (0..n)
            .map(|i| GpuTensor::unplaced(&format!("t{i}"), &[64]))
            .collect()
    }

    fn step(label: &str, reads: &[&GpuTensor], writes: &[&GpuTensor]) -> Step {
        Step {
            label: label.into(),
            reads: reads.iter().map(|t| t.id()).collect(),
            writes: writes.iter().map(|t| t.id()).collect(),
        }
    }

    fn planned(t: &GpuTensor, live: &HashMap<TensorId, Liveness>) -> PlannedTensor {
        PlannedTensor {
            id: t.id(),
            label: t.label().into(),
            bytes: t.size_bytes(),
            live: live.get(&t.id()).cloned().unwrap_or_default(),
        }
    }

    #[test]
    fn lifetimes_follow_the_accesses() {
        let t = ids(4);
        let schedule = Schedule {
            load: vec![step("l0", &[], &[&t[0]]), step("l1", &[&t[0]], &[&t[3]])],
            frame: vec![
                step("f0", &[], &[&t[1]]),
                step("f1", &[&t[1], &t[3]], &[&t[2]]),
                step("f2", &[&t[2]], &[&t[0]]),
                step("f3", &[&t[0]], &[]),
            ],
        };
        let live = schedule.liveness();
        // Load-time scratch reused in the frame: two separate spans.
        assert_eq!(live[&t[0].id()], Liveness::Spans(vec![(0, 1), (4, 5)]));
        assert_eq!(live[&t[1].id()], Liveness::Spans(vec![(2, 3)]));
        assert_eq!(live[&t[2].id()], Liveness::Spans(vec![(3, 4)]));
        // Written at load, read by every frame before any frame writes it.
        assert_eq!(live[&t[3].id()], Liveness::Always);
        assert!(!live[&t[1].id()].overlaps(&live[&t[0].id()]));
        assert!(live[&t[3].id()].overlaps(&live[&t[1].id()]));
        assert!(!Liveness::Never.overlaps(&Liveness::Always));
    }

    #[test]
    fn disjoint_lifetimes_share_and_the_check_passes() {
        let t = ids(3);
        let schedule = Schedule {
            load: vec![],
            frame: vec![
                step("a", &[], &[&t[0]]),
                step("b", &[&t[0]], &[&t[1]]),
                step("c", &[&t[1]], &[&t[2]]),
                step("d", &[&t[2]], &[]),
            ],
        };
        let live = schedule.liveness();
        let plan = MemoryPlan::pack(t.iter().map(|x| planned(x, &live)).collect());
        // t0 and t2 are never live at once; t1 overlaps both.
        assert_eq!(plan.buffer_of[0], plan.buffer_of[2]);
        assert_ne!(plan.buffer_of[0], plan.buffer_of[1]);
        assert_eq!(plan.footprint(), (3 * 256, 2 * 256));
        plan.verify(&schedule).unwrap();
        // A tensor no step touches takes no memory.
        let mut with_idle: Vec<PlannedTensor> = t.iter().map(|x| planned(x, &live)).collect();
        with_idle.push(planned(&GpuTensor::unplaced("idle", &[4096]), &live));
        assert_eq!(MemoryPlan::pack(with_idle).footprint(), (3 * 256, 2 * 256));
    }

    #[test]
    fn a_shortened_lifetime_fails_the_check() {
        let t = ids(2);
        // t0 is read twice; t1 is written between the reads.
        let schedule = Schedule {
            load: vec![],
            frame: vec![
                step("write t0", &[], &[&t[0]]),
                step("first read", &[&t[0]], &[&t[1]]),
                step("read t1", &[&t[1]], &[]),
                step("second read", &[&t[0]], &[]),
            ],
        };
        let live = schedule.liveness();
        let plan = MemoryPlan::pack(t.iter().map(|x| planned(x, &live)).collect());
        assert_ne!(plan.buffer_of[0], plan.buffer_of[1]);
        plan.verify(&schedule).unwrap();
        let short = plan.repacked(|ts| ts[0].live = Liveness::Spans(vec![(0, 0)]));
        assert_eq!(short.buffer_of[0], short.buffer_of[1]);
        let err = short.verify(&schedule).unwrap_err().to_string();
        assert!(err.contains("'second read' reads 't0' after 't1'"), "{err}");
    }
}
