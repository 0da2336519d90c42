//! Which samples each step reads: every epoch a fresh permutation of the samples drawn from the
//! run's seed and the epoch's index, cut into whole batches (the last partial batch of an epoch
//! is dropped, so every step has the trainer's batch). A step's samples depend on nothing but
//! the seed, the step number and the sample count, so a resumed run reads what the
//! uninterrupted one would have.

use crate::error::{Error, Result};
use crate::kernels::optim::ema_momentum;
use crate::train::init::InitRng;

/// A run's data order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Schedule {
    /// Samples in the training data.
    pub samples: usize,
    /// Samples per step.
    pub batch: usize,
    /// The 0-based epoch of step 1 (it sets the EMA's momentum).
    pub start_epoch: u64,
    /// The seed of the permutations.
    pub seed: u64,
}

impl Schedule {
    /// A schedule, refusing a batch larger than the data.
    pub fn new(samples: usize, batch: usize, start_epoch: u64, seed: u64) -> Result<Self> {
        if batch == 0 || samples < batch {
            return Err(Error::Usage(format!(
                "a batch of {batch} from {samples} samples: the batch must be 1 to the number of samples"
            )));
        }
        Ok(Self {
            samples,
            batch,
            start_epoch,
            seed,
        })
    }

    /// Whole batches per epoch.
    pub fn steps_per_epoch(&self) -> u64 {
        (self.samples / self.batch) as u64
    }

    /// The 0-based epoch of `step` (counted from 1).
    pub fn epoch(&self, step: u64) -> u64 {
        self.start_epoch + (step.max(1) - 1) / self.steps_per_epoch()
    }

    /// The EMA momentum of `step`'s epoch, for a ResNet teacher or another.
    pub fn momentum(&self, step: u64, resnet: bool) -> f64 {
        ema_momentum(self.epoch(step), resnet)
    }

    /// The permutation of the samples for `epoch` (Fisher-Yates over a seeded stream).
    pub fn order(&self, epoch: u64) -> Vec<usize> {
        let mut rng = InitRng::new(self.seed ^ epoch.wrapping_mul(0xA24B_AED4_963E_E407));
        let mut order: Vec<usize> = (0..self.samples).collect();
        for i in (1..order.len()).rev() {
            let j = ((rng.unit() * (i + 1) as f64) as usize).min(i);
            order.swap(i, j);
        }
        order
    }

    /// The sample indices of `step` (counted from 1).
    pub fn batch_of(&self, step: u64) -> Vec<usize> {
        let within = ((step.max(1) - 1) % self.steps_per_epoch()) as usize;
        let order = self.order(self.epoch(step));
        order[within * self.batch..][..self.batch].to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_epoch_reads_each_sample_at_most_once() {
        let s = Schedule::new(10, 3, 2, 5).unwrap();
        assert_eq!(s.steps_per_epoch(), 3);
        let mut seen: Vec<usize> = (1..=3).flat_map(|step| s.batch_of(step)).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 9);
        assert_eq!((s.epoch(1), s.epoch(3), s.epoch(4)), (2, 2, 3));
        assert_ne!(s.order(2), s.order(3));
        assert_eq!(s.batch_of(4), s.order(3)[..3]);
        assert!(Schedule::new(2, 3, 0, 0).is_err());
    }
}
