//! `align`: `S_world_sfm`, the similarity that places the SfM model (its
//! own frame, no scale) in the LiDAR world, in the seed paper's three steps
//! and with its gate:
//!
//! 1. the similarity from the two trajectories (SfM keyframe centres
//!    against the odometry's camera positions at the same times,
//!    [`crate::align::trajectory`]), which gives the scale;
//! 2. global registration of the SfM points onto the dense LiDAR map
//!    (FPFH and RANSAC), then
//! 3. ICP refinement ([`crate::align::register`]), both as rigid
//!    corrections of the similarity;
//! 4. the gate ([`crate::align::gate`]): the most refined estimate whose
//!    fitness and inlier RMSE pass, else the similarity alone, else no LiDAR
//!    at all.
//!
//! Outputs: `alignment.json` (what `fuse` reads), `registration.csv` (one
//! row per step: fitness, inlier RMSE, correspondences, the correction),
//! `sfm_points_world.ply` (the SfM points under the kept transform, for
//! overlay checks), and `stage.json` with the same numbers. Given the
//! ground-truth trajectories, `stage.json` also records how far the kept
//! transform is from the one the truth implies (`gt_*`), and how far the
//! map itself is from the truth at the keyframes after the best rigid fit
//! (`gt_map_keyframe_ate_m`): the floor under the registration's error,
//! since the SfM points can only be placed as well as the map they are
//! registered onto is.

use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::align::gate::{decide, Alignment, Decision, GateParams, ALIGNMENT_FILE};
use crate::align::metrics::Evaluator;
use crate::align::register::{register_clouds, RegisterParams, Registration, Step};
use crate::align::source::{triangulated_points, well_triangulated, SourceParams};
use crate::align::trajectory::{align_trajectories, TrajectoryAlignParams, TrajectoryAlignment};
use crate::artifacts::StageWriter;
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::geometry::similarity::{align_points, align_points_rigid, Sim3};
use crate::io::pointcloud::{read_scan, write_scan, PointCloud, ScanFormat};
use crate::io::trajectory::{pose_at, read_tum};
use crate::stages::lidar_map::read_trajectory;
use crate::stages::sfm::PoseRow;
use crate::stages::{Context, Stage};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct AlignParams {
    pub trajectory: TrajectoryAlignParams,
    /// Which SfM points are registered (well triangulated, inside the map).
    pub source: SourceParams,
    pub register: RegisterParams,
    pub gate: GateParams,
}

/// The align stage of a run: reads `ingest`, `lidar-map` (trajectory and
/// dense map) and `sfm` (poses and points).
pub struct AlignStage {
    pub params: AlignParams,
    /// Ground truth `T_world_lidar` at the sweep times (places the truth's
    /// world in the run's) and at the frame times, for the accuracy figures.
    pub ground_truth: Option<PathBuf>,
    pub ground_truth_frames: Option<PathBuf>,
}

impl Stage for AlignStage {
    fn name(&self) -> &'static str {
        "align"
    }

    fn parameters(&self) -> serde_json::Value {
        crate::stages::json(&self.params)
    }

    fn upstream(&self) -> Vec<&'static str> {
        vec!["ingest", "lidar-map", "sfm"]
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(match (&self.ground_truth, &self.ground_truth_frames) {
            (Some(a), Some(b)) => vec![a.clone(), b.clone()],
            _ => Vec::new(),
        })
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let ingested = ctx.ingested()?;
        let truth = match (&self.ground_truth, &self.ground_truth_frames) {
            (Some(scans), Some(frames)) => Some(GroundTruth::read(
                scans,
                frames,
                ingested.log.scans.first().map(|s| s.timestamp_ns),
            )?),
            _ => None,
        };
        run(
            ctx,
            &ingested.log.t_cam_lidar,
            &self.params,
            truth.as_ref(),
            writer,
        )
    }
}

/// The truth, in the run's world: `T_world_lidar` at the frame times.
pub struct GroundTruth {
    world_from_lidar: Vec<(i64, Se3)>,
}

impl GroundTruth {
    /// Read the two TUM files; the run's world is the first sweep's frame,
    /// so the truth is moved by the inverse of its pose at `first_scan`.
    pub fn read(scans: &Path, frames: &Path, first_scan: Option<i64>) -> Result<GroundTruth> {
        let at_scans = read_tum(scans)?;
        let first = at_scans
            .iter()
            .find(|(t, _)| Some(*t) == first_scan)
            .ok_or_else(|| Error::bad_file(scans, "no pose at the first sweep's timestamp"))?;
        let run_from_gt = first.1.inverse();
        let world_from_lidar = read_tum(frames)?
            .into_iter()
            .map(|(t, p)| (t, run_from_gt * p))
            .collect();
        Ok(GroundTruth { world_from_lidar })
    }
}

/// How far a transform is from the truth's, measured on the SfM points.
#[derive(Debug, Clone, Copy, Serialize)]
struct Accuracy {
    rotation_error_deg: f64,
    /// |s / s_true - 1|, percent.
    scale_error_percent: f64,
    /// RMS distance between the SfM points placed by the transform and by
    /// the truth's transform (m), and the centroid's displacement.
    rms_point_error_m: f64,
    centroid_error_m: f64,
}

fn accuracy(estimate: &Sim3, truth: &Sim3, points: &[DVec3]) -> Accuracy {
    let d: Vec<f64> = points
        .iter()
        .map(|p| (estimate.transform_point(*p) - truth.transform_point(*p)).length())
        .collect();
    let centroid = points.iter().sum::<DVec3>() / points.len().max(1) as f64;
    Accuracy {
        rotation_error_deg: estimate.rotation.angle_between(truth.rotation).to_degrees(),
        scale_error_percent: (estimate.scale / truth.scale - 1.0).abs() * 100.0,
        rms_point_error_m: (d.iter().map(|v| v * v).sum::<f64>() / d.len().max(1) as f64).sqrt(),
        centroid_error_m: (estimate.transform_point(centroid) - truth.transform_point(centroid))
            .length(),
    }
}

fn round(v: f64, digits: i32) -> f64 {
    let f = 10f64.powi(digits);
    (v * f).round() / f
}

/// SfM keyframe centres (SfM frame) with their timestamps; every
/// registered keyframe must have one.
fn sfm_centres(path: &Path) -> Result<Vec<(i64, DVec3)>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let rows: Vec<PoseRow> = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(path, format!("not an SfM poses file: {e}")))?;
    rows.iter()
        .map(|r| {
            let t = r.timestamp_ns.ok_or_else(|| {
                Error::bad_file(
                    path,
                    format!(
                        "keyframe {} ({}) has no timestamp: the similarity needs every registered \
                         keyframe's time",
                        r.keyframe, r.frame
                    ),
                )
            })?;
            Ok((t, r.pose.inverse().translation))
        })
        .collect()
}

/// The SfM points registration uses (indices into `points`): well
/// triangulated and, under the similarity `s0`, inside the map's coverage
/// (see [`crate::align::source`]); the counts of each cut go into `writer`.
fn registration_source(
    ctx: &Context,
    points: &[crate::align::source::TriangulatedPoint],
    s0: &Sim3,
    map: &[DVec3],
    params: &SourceParams,
    writer: &mut StageWriter,
) -> Result<Vec<usize>> {
    let good: Vec<usize> = (0..points.len())
        .filter(|&i| well_triangulated(&points[i], params))
        .collect();
    writer.count("sfm_well_triangulated", good.len());
    if good.is_empty() || map.is_empty() {
        return Ok(good);
    }
    let placed: Vec<DVec3> = good
        .iter()
        .map(|&i| s0.transform_point(points[i].xyz))
        .collect();
    let map_f32: Vec<[f32; 3]> = map.iter().map(|p| p.as_vec3().to_array()).collect();
    let near =
        Evaluator::new(ctx.compute, &map_f32, params.overlap_m)?.within(&placed, &Se3::IDENTITY)?;
    let inside: Vec<usize> = good
        .iter()
        .zip(&near)
        .filter(|(_, &n)| n)
        .map(|(&i, _)| i)
        .collect();
    writer.count("sfm_in_map_coverage", inside.len());
    Ok(inside)
}

/// One step's counts into `writer` and its row of `registration.csv`.
fn step(
    writer: &mut StageWriter,
    rows: &mut Vec<Vec<String>>,
    name: &str,
    s: Option<&Step>,
    err: Option<&str>,
) {
    let ev = s.map(|s| s.evaluation);
    if let Some(ev) = ev {
        writer.count(&format!("{name}_fitness"), round(ev.fitness, 4));
        writer.count(&format!("{name}_inlier_rmse_m"), round(ev.inlier_rmse_m, 5));
    }
    if let Some(e) = err {
        writer.warn(format!("{name} registration failed: {e}"));
    }
    let t = s.map(|s| s.transform);
    let or_blank = |v: Option<String>| v.unwrap_or_default();
    rows.push(vec![
        name.to_string(),
        or_blank(ev.map(|e| format!("{:.6}", e.fitness))),
        or_blank(ev.map(|e| format!("{:.6}", e.inlier_rmse_m))),
        or_blank(ev.map(|e| e.correspondences.to_string())),
        or_blank(t.map(|t| format!("{:.6}", t.translation.length()))),
        or_blank(t.map(|t| {
            format!(
                "{:.6}",
                t.rotation.angle_between(glam::DQuat::IDENTITY).to_degrees()
            )
        })),
        err.unwrap_or("").to_string(),
    ]);
}

/// The stage body: see the module notes.
pub fn run(
    ctx: &Context,
    cam_from_lidar: &Se3,
    params: &AlignParams,
    truth: Option<&GroundTruth>,
    writer: &mut StageWriter,
) -> Result<()> {
    let lidar_dir = ctx.stage_dir("lidar-map");
    let sfm_dir = ctx.stage_dir("sfm");
    let lidar = read_trajectory(&lidar_dir.join("trajectory.json"))?;
    let poses_path = sfm_dir.join("poses.json");
    let centres = sfm_centres(&poses_path)?;

    // The keyframes must share a clock with the sweeps: that is bad input,
    // not a registration to gate.
    if let (Some(first), Some(last)) = (lidar.first(), lidar.last()) {
        let inside = centres
            .iter()
            .filter(|(t, _)| *t >= first.0 && *t <= last.0)
            .count();
        if centres.len() >= 3 && inside < 3 {
            return Err(Error::bad_file(
                &poses_path,
                format!(
                    "only {inside} of {} keyframe timestamps fall inside the LiDAR trajectory \
                     ({} .. {} ns): the clocks or logs do not match",
                    centres.len(),
                    first.0,
                    last.0
                ),
            ));
        }
    }
    writer.count("registered_keyframes", centres.len());
    let similarity = align_trajectories(&centres, &lidar, cam_from_lidar, &params.trajectory);
    let (s0, trajectory): (Sim3, Option<TrajectoryAlignment>) = match similarity {
        Ok(a) => (a.world_from_sfm, Some(a)),
        Err(e) => {
            writer.warn(format!("trajectory similarity refused: {e}"));
            writer.count("similarity_refused", e.to_string());
            (Sim3::IDENTITY, None)
        }
    };
    if let Some(a) = &trajectory {
        writer.count("similarity_scale", round(a.world_from_sfm.scale, 6));
        writer.count("similarity_matched", a.matched);
        writer.count("similarity_inliers", a.inliers.len());
        writer.count("similarity_rmse_m", round(a.rmse_m, 4));
        writer.count("similarity_max_error_m", round(a.max_error_m, 4));
    }

    let model = crate::io::colmap::read(&sfm_dir.join("sparse").join("0"))?;
    let sfm_all = triangulated_points(&model);
    let sfm_points: Vec<DVec3> = sfm_all.iter().map(|p| p.xyz).collect();
    let map_path = lidar_dir.join("dense_map.ply");
    let map: Vec<DVec3> = read_scan(&map_path)?
        .cloud
        .points
        .iter()
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .filter(|p| p.is_finite())
        .collect();

    // The SfM points registered (and the accuracy is measured on).
    let mut used: Vec<usize> = Vec::new();
    // Registration runs only from a similarity (the clouds differ in scale otherwise).
    let registration: Option<Registration> = match &trajectory {
        Some(_) => {
            used = registration_source(ctx, &sfm_all, &s0, &map, &params.source, writer)?;
            let source: Vec<DVec3> = used
                .iter()
                .map(|&i| s0.transform_point(sfm_all[i].xyz))
                .collect();
            // Normals face the first sweep's sensor, where the map began.
            let viewpoint = lidar.first().map_or(DVec3::ZERO, |p| p.1.translation);
            let mut register = params.register.clone();
            if let Some(g) = &mut register.global {
                g.viewpoint = viewpoint.to_array();
            }
            match register_clouds(ctx.compute, &source, &map, &register) {
                Ok(r) => Some(r),
                Err(e) => {
                    writer.warn(format!(
                        "cloud registration not possible ({} SfM points, {} map points): {e}",
                        source.len(),
                        map.len()
                    ));
                    None
                }
            }
        }
        None => None,
    };

    let icp = registration.as_ref().and_then(|r| r.icp_step());
    let global = registration.as_ref().and_then(|r| r.global_step());
    let icp_quality = registration.as_ref().and_then(|r| match &r.icp {
        Ok((s, refined)) => Some(crate::align::gate::Quality {
            degenerate_directions: refined.degenerate_directions,
            ..s.evaluation.quality()
        }),
        Err(_) => None,
    });
    let (decision, reason) = decide(
        &params.gate,
        icp_quality,
        global.map(|s| s.evaluation.quality()),
        trajectory.as_ref().map(|a| a.rmse_m),
    );
    let correction = match decision {
        Decision::Icp => icp.map(|s| s.transform),
        Decision::Global => global.map(|s| s.transform),
        Decision::Similarity | Decision::Vanilla => None,
    };
    let world_from_sfm = match correction {
        Some(c) => Sim3::from_se3(&c).compose(&s0),
        None => s0,
    };
    tracing::info!(?decision, "{reason}");
    writer.count(
        "decision",
        serde_json::to_value(decision).expect("serialises"),
    );
    writer.count("lidar_reinforcement", decision.lidar_reinforcement());
    writer.count("gate_reason", reason.clone());
    writer.count("scale", round(world_from_sfm.scale, 6));

    let mut rows = Vec::new();
    if let Some(r) = &registration {
        writer.count("registered_sfm_points", r.source_points);
        writer.count("map_points", r.target_points);
        writer.count("icp_target_points", r.icp_target_points);
        let initial = Step {
            transform: Se3::IDENTITY,
            evaluation: r.initial,
        };
        step(writer, &mut rows, "similarity", Some(&initial), None);
        match &r.global {
            Some(Ok((s, report))) => {
                step(writer, &mut rows, "global", Some(s), None);
                writer.count("global_matches", report.matches);
                writer.count("global_ransac_inliers", report.ransac.inliers);
                writer.count("global_ransac_hypotheses", report.ransac.hypotheses);
            }
            Some(Err(e)) => step(writer, &mut rows, "global", None, Some(e)),
            None => {}
        }
        match &r.icp {
            Ok((s, refined)) => {
                step(writer, &mut rows, "icp", Some(s), None);
                writer.count("icp_iterations", refined.iterations);
                writer.count("icp_converged", refined.converged);
            }
            Err(e) => step(writer, &mut rows, "icp", None, Some(e)),
        }
        writer.count("eval_distance_m", params.register.eval_distance_m);
        writer.count("global_seconds", round(r.global_seconds, 3));
        writer.count("icp_target_seconds", round(r.icp_target_seconds, 3));
        writer.count("icp_seconds", round(r.icp_seconds, 3));
    }
    writer.write_csv(
        "registration.csv",
        &[
            "step",
            "fitness",
            "inlier_rmse_m",
            "correspondences",
            "correction_m",
            "correction_deg",
            "error",
        ],
        rows,
    )?;

    if let (Some(truth), Some(_)) = (truth, &trajectory) {
        let lidar_from_cam = cam_from_lidar.inverse();
        let (mut src, mut dst, mut odo) = (Vec::new(), Vec::new(), Vec::new());
        for &(t, c) in &centres {
            if let (Some(p), Some(q)) = (pose_at(&truth.world_from_lidar, t), pose_at(&lidar, t)) {
                src.push(c);
                dst.push((p * lidar_from_cam).translation);
                odo.push((q * lidar_from_cam).translation);
            }
        }
        match align_points(&src, &dst) {
            Some(true_sim) => {
                // Over the registered points: the region both sensors saw
                // (all points would weigh SfM points 200 m out by their lever arm).
                let region: Vec<DVec3> = used.iter().map(|&i| sfm_all[i].xyz).collect();
                let kept = accuracy(&world_from_sfm, &true_sim, &region);
                let first = accuracy(&s0, &true_sim, &region);
                // The map is in the odometry's world, which is off the
                // truth's by the odometry's own error: the odometry's camera
                // centres at the keyframes, after the rigid motion that fits
                // them best onto the true ones (as ATE aligns trajectories),
                // are still this far from them, and a registration onto the
                // map cannot be closer to the truth than the map is.
                if let Some(map_from_truth) = align_points_rigid(&dst, &odo) {
                    let rms = (dst
                        .iter()
                        .zip(&odo)
                        .map(|(a, b)| (map_from_truth.transform_point(*a) - *b).length_squared())
                        .sum::<f64>()
                        / dst.len().max(1) as f64)
                        .sqrt();
                    writer.count("gt_map_keyframe_ate_m", round(rms, 4));
                }
                writer.count("gt_rotation_error_deg", round(kept.rotation_error_deg, 4));
                writer.count("gt_scale_error_percent", round(kept.scale_error_percent, 4));
                writer.count("gt_rms_point_error_m", round(kept.rms_point_error_m, 4));
                writer.count("gt_centroid_error_m", round(kept.centroid_error_m, 4));
                writer.count(
                    "gt_similarity_rotation_error_deg",
                    round(first.rotation_error_deg, 4),
                );
                writer.count(
                    "gt_similarity_rms_point_error_m",
                    round(first.rms_point_error_m, 4),
                );
            }
            None => writer.warn("ground truth given but too few keyframes lie on it"),
        }
    }

    // The SfM points where the kept transform puts them.
    let placed = PointCloud {
        points: sfm_points
            .iter()
            .map(|p| world_from_sfm.transform_point(*p).as_vec3().to_array())
            .collect(),
        rgb: Some(sfm_all.iter().map(|p| p.rgb).collect()),
        ..Default::default()
    };
    write_scan(
        &writer.dir().join("sfm_points_world.ply"),
        &placed,
        ScanFormat::Ply,
    )?;
    writer.record_output("sfm_points_world.ply");
    let alignment = Alignment {
        world_from_sfm,
        decision,
        lidar_reinforcement: decision.lidar_reinforcement(),
        reason,
    };
    writer.write(
        ALIGNMENT_FILE,
        &serde_json::to_vec_pretty(&alignment).expect("alignment serialises"),
    )?;
    Ok(())
}
