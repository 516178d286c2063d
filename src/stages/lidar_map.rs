//! `lidar-map`: odometry over the ingested sweeps and the aggregated map.
//!
//! Outputs: `trajectory.tum` and `trajectory.json` (`T_world_lidar` at each
//! sweep's timestamp, ns), `map.ply` (the voxel map, world frame),
//! `scans.csv` (per-sweep registration figures). With a ground-truth
//! trajectory given explicitly (the pipeline never looks into a log's `gt/`
//! by itself), `stage.json` also records ATE RMSE and drift.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::artifacts::StageWriter;
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::io::pointcloud::{read_scan, write_scan, PointCloud, ScanFormat};
use crate::io::trajectory::{evaluate, read_tum, to_tum, TrajectoryError};
use crate::lidar::dense_map::{DenseMap, DenseMapParams};
use crate::lidar::odometry::{Odometry, OdometryParams};
use crate::stages::ingest::IngestedLog;
use crate::stages::{Context, Stage};

/// One row of `trajectory.json`, as written and as read back.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PoseRow {
    index: u32,
    timestamp_ns: i64,
    #[serde(rename = "T_world_lidar")]
    pose: Se3,
}

/// The lidar-map stage of a run: reads `ingest`, and the ground-truth
/// trajectory when one is given.
pub struct LidarMapStage {
    pub params: OdometryParams,
    /// The dense map for fusion (`dense_map.ply`).
    pub dense_map: DenseMapParams,
    /// TUM `T_world_lidar` at the sweep times, for ATE / drift.
    pub ground_truth: Option<PathBuf>,
}

impl Stage for LidarMapStage {
    fn name(&self) -> &'static str {
        "lidar-map"
    }

    fn parameters(&self) -> serde_json::Value {
        let mut p = crate::stages::json(&self.params);
        p["dense_map"] = crate::stages::json(&self.dense_map);
        p
    }

    fn upstream(&self) -> Vec<&'static str> {
        vec!["ingest"]
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(self.ground_truth.iter().cloned().collect())
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let ingested = ctx.ingested()?;
        run(
            ctx.compute,
            &ingested,
            &self.params,
            &self.dense_map,
            self.ground_truth.as_deref(),
            writer,
        )?;
        Ok(())
    }
}

/// The map is called prior-dominated when more than this share of its
/// sweeps kept some direction from the motion prior (`stage.json` then
/// carries a warning that says which).
pub const PRIOR_DOMINATED_SHARE: f64 = 0.5;

/// Per-direction counts of the sweeps that coasted on the motion prior
/// (`coasting_scans_<rx|ry|rz|tx|ty|tz>`; a sweep registered on the prior
/// alone counts in all six), and the prior-dominated warning.
fn record_coasting(writer: &mut StageWriter, per_axis: &[usize; 6], any: usize, scans: usize) {
    writer.count("coasting_scans", any);
    let mut dominated = Vec::new();
    for (k, &n) in per_axis.iter().enumerate() {
        let name = crate::lidar::icp::axis_names(1 << k);
        writer.count(&format!("coasting_scans_{name}"), n);
        if n as f64 > PRIOR_DOMINATED_SHARE * scans as f64 {
            dominated.push(format!("{name} in {n}"));
        }
    }
    writer.count("prior_dominated", !dominated.is_empty());
    if !dominated.is_empty() {
        writer.warn(format!(
            "the map is prior-dominated: more than {:.0} % of the {scans} sweeps kept a direction \
             from the motion prior ({}); the trajectory there is extrapolated, not measured",
            100.0 * PRIOR_DOMINATED_SHARE,
            dominated.join(", ")
        ));
    }
}

pub struct LidarMapOutput {
    pub poses: Vec<(i64, Se3)>,
    pub error: Option<TrajectoryError>,
}

/// The stage body, into `writer`.
pub fn run(
    compute: &Compute,
    ingested: &IngestedLog,
    params: &OdometryParams,
    dense_map: &DenseMapParams,
    ground_truth: Option<&Path>,
    writer: &mut StageWriter,
) -> Result<LidarMapOutput> {
    let scans = &ingested.log.scans;
    if scans.is_empty() {
        return Err(Error::bad_file(&ingested.log.root, "the log has no scans"));
    }
    let sweep_ns = if scans.len() > 1 {
        let mut d: Vec<i64> = scans
            .windows(2)
            .map(|w| w[1].timestamp_ns - w[0].timestamp_ns)
            .collect();
        d.sort_unstable();
        d[d.len() / 2]
    } else {
        100_000_000
    };
    // Bad dense-map parameters fail before the odometry's work, not after.
    let mut dense = DenseMap::new(dense_map.clone())?;
    let mut odo = Odometry::new(params.clone());
    let mut rows = Vec::new();
    let mut prior_used = 0;
    let mut degenerate = 0;
    let (mut coasting, mut coasting_any) = ([0usize; 6], 0);
    let bar = crate::progress::bar(scans.len() as u64, "lidar-map");
    for scan in scans {
        let loaded = read_scan(&scan.path)?;
        let r = odo.register_scan(compute, &loaded.cloud, sweep_ns)?;
        if let Some(why) = &r.used_prior {
            prior_used += 1;
            writer.warn(format!(
                "{}: motion prior used ({why})",
                scan.path.display()
            ));
        }
        let mask = if r.used_prior.is_some() {
            0x3f
        } else {
            r.degenerate_mask
        };
        for (k, n) in coasting.iter_mut().enumerate() {
            *n += (mask >> k & 1) as usize;
        }
        coasting_any += (mask != 0) as usize;
        if r.degenerate_directions > 0 {
            degenerate += 1;
            writer.warn(format!(
                "{}: {} direction(s) unconstrained by the geometry ({}), kept from the prior",
                scan.path.display(),
                r.degenerate_directions,
                r.degenerate_axes
            ));
        }
        rows.push(vec![
            scan.index.to_string(),
            scan.timestamp_ns.to_string(),
            r.points_in.to_string(),
            r.points_source.to_string(),
            r.iterations.to_string(),
            r.correspondences.to_string(),
            format!("{:.5}", r.rmse_m),
            format!("{:.4}", r.threshold_m),
            r.degenerate_directions.to_string(),
            r.degenerate_axes.clone(),
            format!("{:.5}", r.weakest_share.0),
            format!("{:.5}", r.weakest_share.1),
            r.used_prior.is_some().to_string(),
        ]);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let poses: Vec<(i64, Se3)> = scans
        .iter()
        .map(|s| s.timestamp_ns)
        .zip(odo.trajectory())
        .collect();

    writer.write("trajectory.tum", to_tum(&poses).as_bytes())?;
    let json: Vec<PoseRow> = scans
        .iter()
        .zip(&poses)
        .map(|(s, (t, p))| PoseRow {
            index: s.index,
            timestamp_ns: *t,
            pose: *p,
        })
        .collect();
    writer.write(
        "trajectory.json",
        &serde_json::to_vec_pretty(&json).expect("poses serialise"),
    )?;
    writer.write_csv(
        "scans.csv",
        &[
            "scan",
            "timestamp_ns",
            "points",
            "source_points",
            "iterations",
            "correspondences",
            "rmse_m",
            "threshold_m",
            "degenerate_directions",
            "degenerate_axes",
            "weakest_rotation_share",
            "weakest_translation_share",
            "used_prior",
        ],
        rows,
    )?;
    let map = odo.map_points();
    let cloud = PointCloud {
        points: map.iter().map(|p| p.as_vec3().to_array()).collect(),
        ..Default::default()
    };
    write_scan(&writer.dir().join("map.ply"), &cloud, ScanFormat::Ply)?;
    writer.record_output("map.ply");
    // The dense map needs the final poses (the first sweeps are re-deskewed
    // once the motion is known), so the sweeps are read a second time.
    let mut with_intensity = true;
    for scan in scans {
        let loaded = read_scan(&scan.path)?;
        with_intensity &= loaded.cloud.intensity.is_some();
        dense.add_sweep(&loaded.cloud, scan.timestamp_ns, &poses);
    }
    let dense_cloud = dense.cloud(with_intensity);
    write_scan(
        &writer.dir().join("dense_map.ply"),
        &dense_cloud,
        ScanFormat::Ply,
    )?;
    writer.record_output("dense_map.ply");
    writer.count("dense_map_points", dense_cloud.len());
    writer.count("dense_map_points_in", dense.points_in());
    writer.count("scans", scans.len());
    writer.count("map_points", map.len());
    writer.count("prior_used", prior_used);
    writer.count("degenerate_scans", degenerate);
    record_coasting(writer, &coasting, coasting_any, scans.len());
    let error = match ground_truth {
        Some(path) => {
            let truth = read_tum(path)?;
            let e = evaluate(&poses, &truth).ok_or_else(|| {
                Error::bad_file(
                    path,
                    "no ground-truth pose shares a timestamp with the sweeps",
                )
            })?;
            writer.count("gt_matched", e.matched);
            writer.count("ate_rmse_m", e.ate_rmse_m);
            writer.count("drift_percent", e.drift_percent);
            writer.count("path_length_m", e.path_length_m);
            writer.count("max_rotation_error_deg", e.max_rotation_error_deg);
            Some(e)
        }
        None => None,
    };
    Ok(LidarMapOutput { poses, error })
}

/// `trajectory.json` of a lidar-map stage folder: `T_world_lidar` at each
/// sweep's timestamp (ns), in sweep order. What keyframes (motion) and
/// colorize read.
pub fn read_trajectory(path: &Path) -> Result<Vec<(i64, Se3)>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let rows: Vec<PoseRow> = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(path, format!("not a lidar-map trajectory: {e}")))?;
    Ok(rows.into_iter().map(|r| (r.timestamp_ns, r.pose)).collect())
}
