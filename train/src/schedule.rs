//! Learning-rate step decay and the staged training schedule.
//!
//! The paper trains in two stages (few iterations first, then more iterations at a lower rate);
//! on two CPU cores the first stage also uses fewer points. The presets below are the schedule
//! written down in `train/README.md`, chosen from measured seconds per step.

use serde::{Deserialize, Serialize};

/// `lr(step) = base * gamma ^ floor(step / every)`, after a linear warm-up of `warmup` steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepDecay {
    pub base: f64,
    pub gamma: f64,
    pub every: u64,
    pub warmup: u64,
}

impl StepDecay {
    pub fn lr(&self, step: u64) -> f64 {
        let decayed = self.base * self.gamma.powi((step / self.every.max(1)) as i32);
        if self.warmup > 0 && step < self.warmup {
            decayed * (step + 1) as f64 / self.warmup as f64
        } else {
            decayed
        }
    }
}

/// Settings that define one training stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StagePreset {
    pub points: usize,
    pub iterations: usize,
    pub batch: usize,
    pub lr: StepDecay,
    /// Loss weight of prediction 0 (the initial flow) and of each later prediction.
    pub weight_first: f64,
    pub weight_rest: f64,
}

/// Stage 1: pre-training with few points and iterations (paper: 3 iterations, lr 1e-3, halved).
/// Stage 2: fine-tuning at the full 8192 points and more iterations at a lower rate
/// (paper: 7 iterations, lr 1.25e-4).
pub fn stage_preset(stage: u32) -> Option<StagePreset> {
    match stage {
        1 => Some(StagePreset {
            points: 2048,
            iterations: 3,
            batch: 1,
            lr: StepDecay {
                base: 1e-3,
                gamma: 0.5,
                every: 4000,
                warmup: 50,
            },
            weight_first: 0.7,
            weight_rest: 0.4,
        }),
        2 => Some(StagePreset {
            points: 8192,
            iterations: 7,
            batch: 1,
            lr: StepDecay {
                base: 1.25e-4,
                gamma: 0.5,
                every: 2000,
                warmup: 0,
            },
            weight_first: 0.5,
            weight_rest: 0.2,
        }),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_decay_halves() {
        let s = StepDecay {
            base: 1e-3,
            gamma: 0.5,
            every: 10,
            warmup: 0,
        };
        assert_eq!(s.lr(0), 1e-3);
        assert_eq!(s.lr(9), 1e-3);
        assert_eq!(s.lr(10), 5e-4);
        assert_eq!(s.lr(25), 2.5e-4);
    }

    #[test]
    fn warmup_ramps_linearly() {
        let s = StepDecay {
            base: 1.0,
            gamma: 0.5,
            every: 100,
            warmup: 4,
        };
        assert_eq!(s.lr(0), 0.25);
        assert_eq!(s.lr(3), 1.0);
        assert_eq!(s.lr(4), 1.0);
    }

    #[test]
    fn presets_exist() {
        assert_eq!(stage_preset(1).unwrap().points, 2048);
        assert_eq!(stage_preset(2).unwrap().iterations, 7);
        assert!(stage_preset(3).is_none());
    }
}
