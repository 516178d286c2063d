//! `colorize`: give the dense LiDAR map (`lidar-map/dense_map.ply`) the
//! colours of the ERP frames, through the odometry poses and the extrinsic,
//! with occlusion (`kernels::colorize`).
//!
//! Each paired frame's camera pose is `T_world_lidar(t_frame) * T_lidar_cam`,
//! with the LiDAR pose interpolated in time along the trajectory. Outputs:
//! `coloured_map.ply` (x y z + red green blue, seen points only: unseen ones
//! are flagged in `stage.json` counts and left out of later stages) and
//! `frames.csv` (points each frame coloured). `stage.json` counts the share
//! coloured overall and among the points within 30 m of some frame's camera
//! (what the frames can be expected to resolve); with ground-truth surface
//! colours given explicitly (and the transform from their world into the
//! run's), also the mean and median colour error against them.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::artifacts::StageWriter;
use crate::error::{Error, Result};
use crate::geometry::kdtree::KdTree;
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::io::image::{load_image, unpack};
use crate::io::pointcloud::{read_scan, write_scan, PointCloud, ScanFormat};
use crate::io::trajectory::pose_at;
use crate::kernels::colorize::{colorize, ColorizeOptions, View, OCCLUSION, UNSEEN_FRAME};
use crate::stages::ingest::IngestedLog;
use crate::stages::lidar_map::read_trajectory;
use crate::stages::{Context, Stage};

/// The colorize stage of a run: reads `ingest` and `lidar-map`; with
/// ground-truth surface colours, the colour error against them.
pub struct ColorizeStage {
    pub options: ColorizeOptions,
    /// A coloured cloud of the true surface colours, in the ground truth's world.
    pub gt_colours: Option<PathBuf>,
    /// The ground-truth TUM trajectory of `T_world_lidar`: it places the
    /// ground-truth colours in the run's world (without it they are taken
    /// to be in the run's world already).
    pub ground_truth: Option<PathBuf>,
}

impl ColorizeStage {
    /// The ground-truth colours and the transform from their world into
    /// the run's, the first sweep's frame: the inverse of the first
    /// sweep's ground-truth pose.
    fn gt_colours(&self, ingested: &IngestedLog) -> Result<Option<(&Path, Se3)>> {
        let Some(colours) = &self.gt_colours else {
            return Ok(None);
        };
        let Some(trajectory) = &self.ground_truth else {
            return Ok(Some((colours, Se3::IDENTITY)));
        };
        let truth = crate::io::trajectory::read_tum(trajectory)?;
        let first_scan = ingested.log.scans.first().map(|s| s.timestamp_ns);
        let first = truth
            .iter()
            .find(|(t, _)| Some(*t) == first_scan)
            .ok_or_else(|| Error::bad_file(trajectory, "no pose at the first sweep's timestamp"))?;
        Ok(Some((colours, first.1.inverse())))
    }
}

impl Stage for ColorizeStage {
    fn name(&self) -> &'static str {
        "colorize"
    }

    fn parameters(&self) -> serde_json::Value {
        // The map read and the occlusion test decide the outputs as much as
        // the options: recorded (and fingerprinted) so that a run folder
        // coloured otherwise is redone, not reused.
        let mut p = crate::stages::json(&self.options);
        p["map"] = MAP_FILE.into();
        p["occlusion"] = OCCLUSION.into();
        p
    }

    fn upstream(&self) -> Vec<&'static str> {
        vec!["ingest", "lidar-map"]
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        // The trajectory is read only to place the ground-truth colours.
        let mut files: Vec<PathBuf> = self.gt_colours.iter().cloned().collect();
        if self.gt_colours.is_some() {
            files.extend(self.ground_truth.iter().cloned());
        }
        Ok(files)
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let ingested = ctx.ingested()?;
        let gt = self.gt_colours(&ingested)?;
        run(
            ctx.compute,
            &ingested,
            &ctx.stage_dir("lidar-map"),
            &self.options,
            gt,
            writer,
        )
    }
}

/// The map colorize colours, in the lidar-map folder: the dense map.
pub const MAP_FILE: &str = "dense_map.ply";

/// Coverage is also counted among the points this near to some frame's
/// camera (metres): farther away a point covers under a pixel of a frame.
pub const NEAR_M: f64 = 30.0;

/// The stage body, into `writer`: the dense map of the lidar-map folder
/// `map_dir` coloured from the paired frames; `gt_colours` is a coloured
/// cloud of true colours and the transform from its world into the run's.
pub fn run(
    compute: &Compute,
    ingested: &IngestedLog,
    map_dir: &Path,
    options: &ColorizeOptions,
    gt_colours: Option<(&Path, Se3)>,
    writer: &mut StageWriter,
) -> Result<()> {
    let map = read_scan(&map_dir.join(MAP_FILE))?.cloud;
    let trajectory = read_trajectory(&map_dir.join("trajectory.json"))?;
    let lidar_from_cam = ingested.log.t_cam_lidar.inverse();
    let frames: Vec<_> = ingested
        .pairing
        .pairs
        .iter()
        .map(|p| &ingested.log.frames[p.frame])
        .collect();
    let poses: Vec<Se3> = frames
        .iter()
        .map(|f| cam_from_world(&trajectory, &lidar_from_cam, f.timestamp_ns))
        .collect();
    let bar = crate::progress::bar(frames.len() as u64, "colorize");
    let views = frames.iter().zip(&poses).map(|(f, &cam_from_world)| {
        let image = load_image(&f.path)?;
        bar.inc(1);
        Ok(View {
            image,
            cam_from_world,
        })
    });
    let colours = colorize(compute, &map.points, views, options)?;
    bar.finish_and_clear();
    let seen = colours.seen();
    if !map.points.is_empty() && seen == 0 {
        return Err(Error::bad_file(
            &ingested.log.calibration_file,
            "no map point lands visibly in any frame: check T_cam_lidar and the frame/scan time bases",
        ));
    }
    let mut per_frame = vec![0u64; frames.len()];
    for &f in &colours.frame {
        if f != UNSEEN_FRAME {
            per_frame[f as usize] += 1;
        }
    }
    writer.write_csv(
        "frames.csv",
        &["frame", "timestamp_ns", "points_coloured"],
        frames.iter().zip(&per_frame).map(|(f, n)| {
            vec![
                f.index.to_string(),
                f.timestamp_ns.to_string(),
                n.to_string(),
            ]
        }),
    )?;
    let keep: Vec<usize> = (0..map.len())
        .filter(|&i| colours.frame[i] != UNSEEN_FRAME)
        .collect();
    let rgb = |i: usize| {
        let c = unpack(colours.colour[i]);
        [c[0], c[1], c[2]]
    };
    let coloured = PointCloud {
        points: keep.iter().map(|&i| map.points[i]).collect(),
        rgb: Some(keep.iter().map(|&i| rgb(i)).collect()),
        ..Default::default()
    };
    write_scan(
        &writer.dir().join("coloured_map.ply"),
        &coloured,
        ScanFormat::Ply,
    )?;
    writer.record_output("coloured_map.ply");
    writer.count("map_points", map.len());
    writer.count("colorized_points", seen);
    writer.count("unseen_points", map.len() - seen);
    writer.count(
        "colorized_fraction",
        if map.is_empty() {
            0.0
        } else {
            seen as f64 / map.len() as f64
        },
    );
    let centres: Vec<glam::DVec3> = poses.iter().map(|p| p.inverse().translation).collect();
    let near = near_any(&map.points, &centres, NEAR_M);
    let near_points = near.iter().filter(|&&n| n).count();
    let near_seen = (0..map.len())
        .filter(|&i| near[i] && colours.frame[i] != UNSEEN_FRAME)
        .count();
    writer.count("points_within_30m", near_points);
    writer.count("colorized_within_30m", near_seen);
    writer.count(
        "colorized_fraction_within_30m",
        if near_points == 0 {
            0.0
        } else {
            near_seen as f64 / near_points as f64
        },
    );
    writer.count("frames", frames.len());
    if let Some((path, run_from_gt)) = gt_colours {
        let mut gt = read_scan(path)?.cloud;
        // Ground truth lives in its own world; the map in the run's (the first sweep's frame).
        for p in &mut gt.points {
            let q = run_from_gt.transform_point(glam::DVec3::new(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
            ));
            *p = q.as_vec3().to_array();
        }
        let gt_rgb = gt
            .rgb
            .as_ref()
            .ok_or_else(|| Error::bad_file(path, "ground truth has no red/green/blue"))?;
        let tree = KdTree::new(&gt.points);
        // In parallel, in point order; sorted after, so the sums and the
        // median do not depend on the split.
        let mut errors: Vec<f64> = keep
            .par_iter()
            .filter_map(|&i| {
                let (nn, _) = tree.knn_within(map.points[i], 1, 0.2);
                let &(_, j) = nn.first()?;
                let (a, b) = (rgb(i), gt_rgb[j as usize]);
                Some(
                    (0..3)
                        .map(|c| (a[c] as f64 - b[c] as f64).abs())
                        .sum::<f64>()
                        / 3.0,
                )
            })
            .collect();
        errors.sort_by(f64::total_cmp);
        if !errors.is_empty() {
            writer.count("gt_matched_points", errors.len());
            writer.count(
                "mean_colour_error",
                errors.iter().sum::<f64>() / errors.len() as f64,
            );
            writer.count("median_colour_error", errors[errors.len() / 2]);
        }
    }
    Ok(())
}

/// `T_cam_world` of a frame taken at `t`: `(T_world_lidar(t) T_lidar_cam)⁻¹`,
/// the LiDAR pose interpolated along the odometry trajectory. The one
/// chain every consumer of a frame's pose uses (colorize, the report's
/// overlay check), so they cannot disagree on it.
pub fn cam_from_world(trajectory: &[(i64, Se3)], lidar_from_cam: &Se3, t: i64) -> Se3 {
    let world_from_lidar = pose_at(trajectory, t).unwrap_or(Se3::IDENTITY);
    (world_from_lidar * *lidar_from_cam).inverse()
}

/// Which points lie within `radius` of at least one of `centres`.
fn near_any(points: &[[f32; 3]], centres: &[glam::DVec3], radius: f64) -> Vec<bool> {
    let r2 = radius * radius;
    points
        .par_iter()
        .map(|p| {
            let p = glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            centres.iter().any(|c| p.distance_squared(*c) <= r2)
        })
        .collect()
}
