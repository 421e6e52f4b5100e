//! Learning-rate schedules. LeRobot's ACT preset has none (constant rates); a warmup + cosine decay
//! is offered for longer runs.

use crate::config::{Schedule, TrainingConfig};
use crate::optim::GroupLr;

/// The factor on the base rates at `step` (0-based, the step about to be taken).
pub fn factor(t: &TrainingConfig, step: u64) -> f64 {
    let warm = if t.warmup_steps > 0 && step < t.warmup_steps {
        (step + 1) as f64 / t.warmup_steps as f64
    } else {
        1.0
    };
    match t.schedule {
        Schedule::Constant => warm,
        Schedule::Cosine => {
            if step < t.warmup_steps {
                return warm;
            }
            let span = t.steps.saturating_sub(t.warmup_steps).max(1) as f64;
            let p = ((step - t.warmup_steps) as f64 / span).min(1.0);
            let cos = 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
            t.min_lr_ratio + (1.0 - t.min_lr_ratio) * cos
        }
    }
}

pub fn rates(t: &TrainingConfig, step: u64) -> GroupLr {
    let f = factor(t, step);
    GroupLr {
        lr: t.lr * f,
        lr_backbone: t.lr_backbone * f,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_is_lerobots_and_cosine_ends_at_the_floor() {
        let mut t = TrainingConfig::default();
        assert_eq!(rates(&t, 0).lr, 1e-5);
        assert_eq!(rates(&t, 99_999).lr_backbone, 1e-5);
        t.schedule = Schedule::Cosine;
        t.warmup_steps = 10;
        t.steps = 110;
        t.min_lr_ratio = 0.1;
        assert!((factor(&t, 0) - 0.1).abs() < 1e-12);
        assert!((factor(&t, 10) - 1.0).abs() < 1e-12);
        assert!((factor(&t, 110) - 0.1).abs() < 1e-12);
        assert!(factor(&t, 60) < 1.0 && factor(&t, 60) > 0.1);
    }
}
