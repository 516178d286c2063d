//! The gate at the end of alignment: which `S_world_sfm` the fusion may
//! trust, and whether it may use the LiDAR at all.
//!
//! The seed paper's advice is to check registration before fusing: a LiDAR
//! cloud placed a few decimetres off seeds Gaussians on the wrong surfaces,
//! which is worse than seeding none. So each step's result has to pass
//! thresholds on fitness and inlier RMSE (Open3D's definitions, see
//! [`crate::align::metrics`]); the most refined step that passes is used,
//! and when none does the LiDAR is left out (the vanilla, SfM-only asset).
//! The decision and every number behind it go into `stage.json` and
//! `alignment.json`, which is what `fuse` reads.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::similarity::Sim3;

/// Which estimate the gate kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Decision {
    /// ICP refinement passed: its transform is used.
    Icp,
    /// ICP missed the thresholds but global registration (FPFH + RANSAC) passed.
    Global,
    /// Neither cloud registration passed; the trajectory similarity did.
    Similarity,
    /// Nothing passed: fuse without LiDAR (the vanilla asset only).
    Vanilla,
}

impl Decision {
    /// Whether fusion may place LiDAR points with the kept transform.
    pub fn lidar_reinforcement(self) -> bool {
        self != Decision::Vanilla
    }
}

/// Thresholds a registration must meet to be used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GateParams {
    /// Least fitness (share of source points with a target neighbour within
    /// the evaluation distance).
    pub min_fitness: f64,
    /// Largest inlier RMSE, metres.
    pub max_rmse_m: f64,
    /// Largest RMS distance between the trajectories under the similarity,
    /// metres, for the similarity alone to be trusted.
    pub max_trajectory_rmse_m: f64,
}

impl Default for GateParams {
    fn default() -> Self {
        GateParams {
            // SfM's sparse points are noisier than LiDAR and include points
            // beyond the LiDAR's range or on surfaces it never saw: half of
            // them within the evaluation distance already means the clouds
            // lie on one another.
            min_fitness: 0.5,
            max_rmse_m: 0.15,
            max_trajectory_rmse_m: 0.25,
        }
    }
}

/// A registration's quality, as the gate reads it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quality {
    pub fitness: f64,
    pub inlier_rmse_m: f64,
    /// Directions of the motion the correspondences left unconstrained (a
    /// plane leaves three, a corridor one): a registration that could not
    /// see them is not trusted, however well its points lie.
    pub degenerate_directions: usize,
}

impl Quality {
    pub fn passes(&self, gate: &GateParams) -> bool {
        self.fitness >= gate.min_fitness
            && self.inlier_rmse_m <= gate.max_rmse_m
            && self.degenerate_directions == 0
    }
}

/// `align/alignment.json`: what the alignment stage decided, for `fuse`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// The kept `S_world_sfm` (SfM frame into the LiDAR world); the
    /// trajectory similarity when the decision is `vanilla`, for reference.
    pub world_from_sfm: Sim3,
    pub decision: Decision,
    /// Whether fusion may use the LiDAR (false exactly when `vanilla`).
    pub lidar_reinforcement: bool,
    /// Why the gate decided as it did, in words.
    pub reason: String,
}

/// File name of the alignment in the stage folder.
pub const ALIGNMENT_FILE: &str = "alignment.json";

/// Read `alignment.json` from the align stage folder `dir`.
pub fn read_alignment(dir: &Path) -> Result<Alignment> {
    let path = dir.join(ALIGNMENT_FILE);
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let a: Alignment = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not an alignment: {e}")))?;
    if a.lidar_reinforcement != a.decision.lidar_reinforcement() {
        return Err(Error::bad_file(
            &path,
            format!(
                "lidar_reinforcement {} contradicts decision {:?}",
                a.lidar_reinforcement, a.decision
            ),
        ));
    }
    Ok(a)
}

/// The gate: the most refined estimate that passes, with the reason.
/// `icp` and `global` are None when that step did not run or failed.
pub fn decide(
    gate: &GateParams,
    icp: Option<Quality>,
    global: Option<Quality>,
    trajectory_rmse_m: Option<f64>,
) -> (Decision, String) {
    let describe = |q: &Option<Quality>| match q {
        Some(q) if q.degenerate_directions > 0 => format!(
            "fitness {:.3}, RMSE {:.4} m, {} directions unconstrained: degenerate geometry",
            q.fitness, q.inlier_rmse_m, q.degenerate_directions
        ),
        Some(q) => format!("fitness {:.3}, RMSE {:.4} m", q.fitness, q.inlier_rmse_m),
        None => "did not run".to_string(),
    };
    let limits = format!(
        "(gate: fitness >= {}, RMSE <= {} m)",
        gate.min_fitness, gate.max_rmse_m
    );
    if icp.is_some_and(|q| q.passes(gate)) {
        return (
            Decision::Icp,
            format!("ICP passed: {} {limits}", describe(&icp)),
        );
    }
    if global.is_some_and(|q| q.passes(gate)) {
        return (
            Decision::Global,
            format!(
                "ICP missed ({}), global registration passed: {} {limits}",
                describe(&icp),
                describe(&global)
            ),
        );
    }
    match trajectory_rmse_m {
        Some(r) if r <= gate.max_trajectory_rmse_m => (
            Decision::Similarity,
            format!(
                "ICP ({}) and global registration ({}) missed {limits}; the trajectory \
                 similarity holds (RMSE {r:.4} m <= {} m)",
                describe(&icp),
                describe(&global),
                gate.max_trajectory_rmse_m
            ),
        ),
        _ => (
            Decision::Vanilla,
            format!(
                "ICP ({}), global registration ({}) and the trajectory similarity ({}) all \
                 missed {limits}: fusing without LiDAR",
                describe(&icp),
                describe(&global),
                trajectory_rmse_m.map_or("not fitted".to_string(), |r| format!("RMSE {r:.4} m"))
            ),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: Quality = Quality {
        fitness: 0.9,
        inlier_rmse_m: 0.02,
        degenerate_directions: 0,
    };
    const BAD: Quality = Quality {
        fitness: 0.2,
        inlier_rmse_m: 0.02,
        degenerate_directions: 0,
    };

    #[test]
    fn the_most_refined_passing_step_wins() {
        let g = GateParams::default();
        assert_eq!(
            decide(&g, Some(GOOD), Some(GOOD), Some(0.01)).0,
            Decision::Icp
        );
        assert_eq!(
            decide(&g, Some(BAD), Some(GOOD), Some(0.01)).0,
            Decision::Global
        );
        assert_eq!(decide(&g, None, None, Some(0.1)).0, Decision::Similarity);
        let (d, why) = decide(&g, Some(BAD), None, Some(0.5));
        assert_eq!(d, Decision::Vanilla);
        assert!(
            why.contains("fitness 0.200") && why.contains("0.5000"),
            "{why}"
        );
        assert_eq!(decide(&g, None, None, None).0, Decision::Vanilla);
        // RMSE alone can fail a step.
        let loose = Quality {
            fitness: 0.95,
            inlier_rmse_m: 0.3,
            ..GOOD
        };
        assert_eq!(decide(&g, Some(loose), None, None).0, Decision::Vanilla);
        // A plane fits perfectly and says nothing about three directions.
        let plane = Quality {
            degenerate_directions: 3,
            ..GOOD
        };
        let (d, why) = decide(&g, Some(plane), None, Some(0.01));
        assert_eq!(d, Decision::Similarity);
        assert!(why.contains("degenerate"), "{why}");
    }

    #[test]
    fn alignment_file_round_trips_and_rejects_contradictions() {
        let dir = std::env::temp_dir().join(format!("omnisplat-gate-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let a = Alignment {
            world_from_sfm: Sim3 {
                scale: 2.0,
                ..Sim3::IDENTITY
            },
            decision: Decision::Icp,
            lidar_reinforcement: true,
            reason: "test".into(),
        };
        std::fs::write(dir.join(ALIGNMENT_FILE), serde_json::to_vec(&a).unwrap()).unwrap();
        assert_eq!(read_alignment(&dir).unwrap(), a);
        let bad = Alignment {
            lidar_reinforcement: false,
            ..a
        };
        std::fs::write(dir.join(ALIGNMENT_FILE), serde_json::to_vec(&bad).unwrap()).unwrap();
        let e = read_alignment(&dir).unwrap_err().to_string();
        assert!(
            e.contains("alignment.json") && e.contains("contradicts"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
