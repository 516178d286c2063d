//! The original 3DGS's optimisation schedule: per-group Adam learning
//! rates (the means' decaying log-linearly) and the SH degree raised every
//! 1,000 iterations. The step itself is `crate::kernels::splat_adam`.
//!
//! Values from graphdeco-inria/gaussian-splatting, `arguments/__init__.py`
//! (`OptimizationParams`, the current version with exposure compensation):
//! `position_lr_init = 0.00016`, `position_lr_final = 0.0000016`,
//! `position_lr_delay_mult = 0.01`, `position_lr_max_steps = 30_000`,
//! `feature_lr = 0.0025`, `opacity_lr = 0.025`, `scaling_lr = 0.005`,
//! `rotation_lr = 0.001`; and `scene/gaussian_model.py`
//! (`training_setup`): the means' rates are scaled by `spatial_lr_scale`
//! (the scene's camera extent), the SH rest uses `feature_lr / 20`, and the
//! means follow `utils/general_utils.get_expon_lr_func` with
//! `lr_delay_steps` left at 0, so the delay multiplier has no effect and the
//! schedule is a pure log-linear decay, clamped at `max_steps`. Older
//! versions of `arguments/__init__.py` (before the exposure parameters)
//! had `opacity_lr = 0.05`, and one `scaling_lr = 0.001`; these are the
//! values of the version that goes with the current `gaussian_model.py`.

use super::device::GROUP_NAMES;

/// Iterations between SH degree increments (`train.py`: `iteration % 1000 == 0`).
pub const SH_DEGREE_INTERVAL: u32 = 1000;

/// The per-group learning rates of a training run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningRates {
    /// The means' rate at step 0 (already times the spatial scale).
    pub means_init: f32,
    /// The means' rate from `max_steps` on (times the spatial scale).
    pub means_final: f32,
    /// Steps over which the means' rate decays.
    pub max_steps: u32,
    pub log_scales: f32,
    pub quats: f32,
    pub opacity_logits: f32,
    pub sh_dc: f32,
    pub sh_rest: f32,
}

impl LearningRates {
    /// The original's defaults for a scene of `spatial_scale` (its
    /// `cameras_extent`: the radius of the camera centres' bounding sphere,
    /// times 1.1).
    pub fn original(spatial_scale: f32) -> Self {
        let feature = 0.0025;
        LearningRates {
            means_init: 0.00016 * spatial_scale,
            means_final: 0.0000016 * spatial_scale,
            max_steps: 30_000,
            log_scales: 0.005,
            quats: 0.001,
            opacity_logits: 0.025,
            sh_dc: feature,
            sh_rest: feature / 20.0,
        }
    }

    /// The means' rate at `step`: `exp((1 - s) ln init + s ln final)` with
    /// `s = min(step / max_steps, 1)`, in f64 (`get_expon_lr_func`, which
    /// the original calls with the 1-based iteration before each step).
    /// With a non-positive end (no logarithm) it interpolates linearly
    /// instead, and with `max_steps` 0 it is the final rate throughout.
    pub fn means_at(&self, step: u32) -> f32 {
        let (a, b) = (self.means_init as f64, self.means_final as f64);
        if self.max_steps == 0 {
            return self.means_final;
        }
        let s = (step as f64 / self.max_steps as f64).min(1.0);
        if a <= 0.0 || b <= 0.0 {
            return ((1.0 - s) * a + s * b) as f32;
        }
        ((1.0 - s) * a.ln() + s * b.ln()).exp() as f32
    }

    /// Every group's rate at `step`, in [`GROUP_NAMES`] order (means,
    /// log_scales, quats, opacity_logits, sh_dc, sh_rest).
    pub fn at(&self, step: u32) -> [f32; 6] {
        let lrs = [
            self.means_at(step),
            self.log_scales,
            self.quats,
            self.opacity_logits,
            self.sh_dc,
            self.sh_rest,
        ];
        debug_assert_eq!(lrs.len(), GROUP_NAMES.len());
        lrs
    }
}

/// The active SH degree at 1-based `iteration`: one more every
/// [`SH_DEGREE_INTERVAL`] iterations, from 0, up to `max_degree` (the
/// original raises it before rendering iteration 1000, 2000, 3000).
pub fn sh_degree_at(iteration: u32, max_degree: u32) -> u32 {
    (iteration / SH_DEGREE_INTERVAL).min(max_degree)
}
