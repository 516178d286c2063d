//! Registration quality exactly as Open3D's `evaluate_registration`
//! reports it, so our numbers read against the seed paper's tables:
//!
//! - **fitness** = (source points whose nearest target point, after the
//!   transform, lies within `max_distance`) / (source points);
//! - **inlier RMSE** = √(Σ d² over those points / their number), 0 when
//!   there are none.
//!
//! The nearest neighbour is found by the neighbour index of the compute
//! device (the voxel grid on a GPU, a k-d tree on the CPU); both give the
//! exact nearest point within the radius, so fitness does not depend on the
//! device. [`brute_force`] is the plain definition the tests compare to.

use glam::DVec3;
use serde::Serialize;

use crate::align::gate::Quality;
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::kernels::voxel_grid::NeighbourIndex;

/// Fitness, inlier RMSE and the correspondence count behind them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Evaluation {
    pub fitness: f64,
    pub inlier_rmse_m: f64,
    pub correspondences: usize,
    /// The distance the evaluation used (m).
    pub max_distance_m: f64,
}

impl Evaluation {
    pub fn quality(&self) -> Quality {
        Quality {
            fitness: self.fitness,
            inlier_rmse_m: self.inlier_rmse_m,
            degenerate_directions: 0,
        }
    }

    fn from_distances(d2: impl Iterator<Item = f64>, sources: usize, max_distance: f64) -> Self {
        let (mut count, mut sse) = (0usize, 0.0);
        for d in d2 {
            count += 1;
            sse += d;
        }
        Evaluation {
            fitness: if sources == 0 {
                0.0
            } else {
                count as f64 / sources as f64
            },
            inlier_rmse_m: if count == 0 {
                0.0
            } else {
                (sse / count as f64).sqrt()
            },
            correspondences: count,
            max_distance_m: max_distance,
        }
    }
}

/// A target cloud indexed for evaluations at one distance.
pub struct Evaluator {
    index: NeighbourIndex,
    max_distance: f64,
}

impl Evaluator {
    /// Index `target` (the grid's voxel is the distance: every neighbour
    /// within it is in the 27 cells around a query).
    pub fn new(compute: &Compute, target: &[[f32; 3]], max_distance: f64) -> Result<Evaluator> {
        if !(max_distance.is_finite() && max_distance > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "evaluation distance must be positive, got {max_distance}"
            )));
        }
        Ok(Evaluator {
            index: NeighbourIndex::build(compute, target, max_distance as f32)?,
            max_distance,
        })
    }

    /// Per source point (moved by `transform`): whether a target point lies
    /// within the distance.
    pub fn within(&self, source: &[DVec3], transform: &Se3) -> Result<Vec<bool>> {
        let queries: Vec<[f32; 3]> = source
            .iter()
            .map(|p| transform.transform_point(*p).as_vec3().to_array())
            .collect();
        let nn = self.index.knn(&queries, 1, self.max_distance as f32)?;
        Ok((0..queries.len())
            .map(|q| nn.of(q).next().is_some())
            .collect())
    }

    /// Fitness and inlier RMSE of `source` moved by `transform` (`T_target_source`).
    pub fn evaluate(&self, source: &[DVec3], transform: &Se3) -> Result<Evaluation> {
        let queries: Vec<[f32; 3]> = source
            .iter()
            .map(|p| transform.transform_point(*p).as_vec3().to_array())
            .collect();
        let nn = self.index.knn(&queries, 1, self.max_distance as f32)?;
        Ok(Evaluation::from_distances(
            (0..queries.len()).filter_map(|q| nn.of(q).next().map(|(_, d2)| d2 as f64)),
            source.len(),
            self.max_distance,
        ))
    }
}

/// The definition itself, every pair compared (tests and tiny clouds).
pub fn brute_force(
    source: &[DVec3],
    target: &[DVec3],
    transform: &Se3,
    max_distance: f64,
) -> Evaluation {
    let max2 = max_distance * max_distance;
    Evaluation::from_distances(
        source.iter().filter_map(|p| {
            let q = transform.transform_point(*p);
            let d2 = target
                .iter()
                .map(|t| (q - *t).length_squared())
                .fold(f64::INFINITY, f64::min);
            (d2 <= max2).then_some(d2)
        }),
        source.len(),
        max_distance,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rng::{hash3, unit};

    #[test]
    fn fitness_and_rmse_equal_the_brute_force_definition() {
        let target: Vec<DVec3> = (0..400u64)
            .map(|i| DVec3::new(unit(hash3(1, i, 0)) * 4.0, unit(hash3(1, i, 1)) * 4.0, 0.0))
            .collect();
        // Half the source near the target, half far above it.
        let source: Vec<DVec3> = (0..300u64)
            .map(|i| {
                let p = target[(i * 7 % 400) as usize];
                let z = if i % 2 == 0 {
                    0.03 * unit(hash3(2, i, 0))
                } else {
                    2.0
                };
                p + DVec3::new(0.0, 0.0, z)
            })
            .collect();
        let moved = Se3::new(
            glam::DQuat::from_rotation_z(0.01),
            DVec3::new(0.02, 0.0, 0.0),
        );
        let ev = Evaluator::new(&Compute::Cpu, &as_f32(&target), 0.1).unwrap();
        let got = ev.evaluate(&source, &moved).unwrap();
        let want = brute_force(&source, &target, &moved, 0.1);
        assert_eq!(got.correspondences, want.correspondences);
        assert!((got.fitness - want.fitness).abs() < 1e-12);
        assert!(
            (got.inlier_rmse_m - want.inlier_rmse_m).abs() < 1e-6,
            "{got:?} {want:?}"
        );
        assert!(got.fitness > 0.45 && got.fitness <= 0.5, "{got:?}");
        // Nothing within reach: fitness 0, RMSE 0 (Open3D's convention).
        let far = Se3::new(glam::DQuat::IDENTITY, DVec3::new(0.0, 0.0, 50.0));
        let none = ev.evaluate(&source, &far).unwrap();
        assert_eq!(
            (none.fitness, none.inlier_rmse_m, none.correspondences),
            (0.0, 0.0, 0)
        );
        assert_eq!(ev.evaluate(&[], &far).unwrap().fitness, 0.0);
    }

    fn as_f32(p: &[DVec3]) -> Vec<[f32; 3]> {
        p.iter().map(|p| p.as_vec3().to_array()).collect()
    }
}
