//! `omnisplat sfm`: rig-aware spherical SfM on the keyframes' cube faces,
//! exported as a COLMAP dataset.
//!
//! Reads a cubemap stage folder (`cameras.json` + face PNGs). ORB runs on
//! every face (GPU or CPU), features become bearings in the panorama frame,
//! keyframe pairs (sequential window + loop candidates) are matched and
//! verified by an essential matrix on bearings, tracks are merged across
//! pairs, and `sfm::incremental` reconstructs one pose per keyframe. Outputs:
//!
//! - `sparse/0/{cameras,images,points3D}.{bin,txt}` and `images/` (the face
//!   files under the names the model uses): a dataset any 3DGS trainer reads;
//! - `poses.json` (`T_rig_sfm` per keyframe), `trajectory.tum` (`T_sfm_rig`
//!   at the keyframe times, when they are known), `points.ply` (the sparse
//!   coloured cloud);
//! - `faces.csv` (per-face keypoints, inlier observations, registered),
//!   `pairs.csv`, `keyframes.csv`;
//! - `stage.json` counts: the seed paper's "SfM rec." ratio (registered faces
//!   / 6 × keyframes), reprojection error statistics, failures, and with
//!   ground truth the pose accuracy after a similarity alignment.
//!
//! Keyframes that cannot be registered (black, overexposed or all-sky
//! frames; no overlap) are counted failures with a reason in `stage.json`.
//! When no pair can initialise the model (no motion, too few matches), the
//! stage still records the failure in `stage.json`, writes no model, and
//! returns an error naming the reason.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::artifacts::{StageRecord, StageWriter};
use crate::error::{Error, Result};
use crate::geometry::cubemap::Face;
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::io::image::{load_image, PackedImage};
use crate::io::pointcloud::{write_scan, PointCloud, ScanFormat};
use crate::io::trajectory::to_tum;
use crate::sfm::bundle::residuals_px;
use crate::sfm::evaluate::{evaluate, PoseAccuracy};
use crate::sfm::export::to_colmap;
use crate::sfm::features::OrbParams;
use crate::sfm::incremental::{reconstruct, MapperParams, Reconstruction};
use crate::sfm::matching::{
    match_candidates, select_pairs, verify_pair, MatchParams, VerifiedPair,
};
use crate::sfm::rig::{extract_rig, RigFeatures};
use crate::sfm::tracks;
use crate::stages::{Context, Stage};

#[derive(Debug, Clone, Serialize)]
pub struct SfmParams {
    /// ORB settings; `orb.max_features` is replaced by [`SfmParams::features_per_face`].
    pub orb: OrbParams,
    /// Keypoints per face; None scales with the face: 1000 per 512 px of
    /// side, between 500 and 3000. Wide-baseline real captures need the
    /// density (the four 1344 px real panoramas register 2 of 4 keyframes
    /// with 1000 per face, all 4 with 2000), while brute-force matching
    /// cost grows with its square.
    pub max_features_per_face: Option<usize>,
    pub matching: MatchParams,
    pub mapper: MapperParams,
    /// A face with at least this many keypoints counts as textured.
    pub min_textured_keypoints: usize,
}

impl SfmParams {
    pub fn features_per_face(&self, face_size: u32) -> usize {
        self.max_features_per_face.unwrap_or_else(|| {
            (1000.0 * face_size as f64 / 512.0)
                .round()
                .clamp(500.0, 3000.0) as usize
        })
    }
}

impl Default for SfmParams {
    fn default() -> Self {
        SfmParams {
            orb: OrbParams::default(),
            max_features_per_face: None,
            matching: MatchParams::default(),
            mapper: MapperParams::default(),
            min_textured_keypoints: 50,
        }
    }
}

/// Ground truth for the accuracy figures: `T_world_lidar` at the frame
/// times (interpolated where needed) and the rig's `T_lidar_cam`.
pub struct Truth<'a> {
    pub world_from_lidar: &'a [(i64, Se3)],
    pub lidar_from_cam: Se3,
}

#[derive(Deserialize)]
struct CamerasFile {
    frames: Vec<CameraFrame>,
}

#[derive(Deserialize)]
struct CameraFrame {
    frame: String,
    faces: Vec<CameraFace>,
}

#[derive(Deserialize)]
struct CameraFace {
    face: String,
    file: String,
    width: u32,
    height: u32,
}

/// One keyframe's six face files, in `Face::ALL` order.
#[derive(Debug, Clone)]
pub struct KeyframeFaces {
    pub frame: String,
    pub files: [PathBuf; 6],
    pub size: u32,
}

/// The keyframes of a cubemap stage folder, checked: six square faces of
/// one size, named F R B L U D, every file present.
pub fn read_cubemap(dir: &Path) -> Result<Vec<KeyframeFaces>> {
    let path = dir.join("cameras.json");
    let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let file: CamerasFile = serde_json::from_slice(&text)
        .map_err(|e| Error::bad_file(&path, format!("not a cubemap cameras.json: {e}")))?;
    let mut out = Vec::with_capacity(file.frames.len());
    let mut size = None;
    let mut seen = std::collections::BTreeSet::new();
    for f in file.frames {
        // Frame names become file names in images/ and COLMAP image names
        // (whose text format splits on whitespace).
        if f.frame.is_empty()
            || f.frame.contains(['/', '\\'])
            || f.frame.contains("..")
            || f.frame.chars().any(char::is_whitespace)
        {
            return Err(Error::bad_file(
                &path,
                format!(
                    "frame name {:?} cannot name image files (no slashes, '..' or spaces)",
                    f.frame
                ),
            ));
        }
        if !seen.insert(f.frame.clone()) {
            return Err(Error::bad_file(
                &path,
                format!("frame {} is listed twice", f.frame),
            ));
        }
        let letters: Vec<&str> = f.faces.iter().map(|c| c.face.as_str()).collect();
        let want: Vec<&str> = Face::ALL.iter().map(|f| f.letter()).collect();
        if letters != want {
            return Err(Error::bad_file(
                &path,
                format!(
                    "frame {} lists faces {letters:?}, expected {want:?}",
                    f.frame
                ),
            ));
        }
        let s = f.faces[0].width;
        if f.faces.iter().any(|c| c.width != s || c.height != s) || *size.get_or_insert(s) != s {
            return Err(Error::bad_file(
                &path,
                format!(
                    "frame {}: faces must all be square and of one size",
                    f.frame
                ),
            ));
        }
        let files: [PathBuf; 6] = std::array::from_fn(|i| dir.join(&f.faces[i].file));
        if let Some(missing) = files.iter().find(|p| !p.is_file()) {
            return Err(Error::bad_file(
                missing,
                "face image listed in cameras.json is missing",
            ));
        }
        out.push(KeyframeFaces {
            frame: f.frame,
            files,
            size: s,
        });
    }
    if out.is_empty() {
        return Err(Error::bad_file(&path, "no frames to reconstruct"));
    }
    Ok(out)
}

fn load_faces(k: &KeyframeFaces) -> Result<[PackedImage; 6]> {
    let v = k
        .files
        .iter()
        .map(|p| {
            let img = load_image(p)?;
            if img.width != k.size || img.height != k.size {
                return Err(Error::bad_file(
                    p,
                    format!(
                        "is {}x{}, cameras.json says {}",
                        img.width, img.height, k.size
                    ),
                ));
            }
            Ok(img)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(v.try_into().expect("six faces"))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn round(x: f64, digits: i32) -> f64 {
    let s = 10f64.powi(digits);
    (x * s).round() / s
}

/// Where the sfm stage finds its cube faces.
#[derive(Debug, Clone)]
pub enum SfmSource {
    /// The run's `cubemap` stage, timed by `ingest`; with a TUM trajectory
    /// of `T_world_lidar` at the frame times, the pose accuracy.
    Run {
        ground_truth_frames: Option<PathBuf>,
    },
    /// A cubemap stage folder given by path (`omnisplat sfm --cubemap`),
    /// whose `cameras.json` and faces are digested as inputs.
    Cubemap(PathBuf),
}

pub struct SfmStage {
    pub params: SfmParams,
    pub source: SfmSource,
}

impl Stage for SfmStage {
    fn name(&self) -> &'static str {
        "sfm"
    }

    fn parameters(&self) -> serde_json::Value {
        crate::stages::json(&self.params)
    }

    fn upstream(&self) -> Vec<&'static str> {
        match self.source {
            SfmSource::Run { .. } => vec!["ingest", "cubemap"],
            SfmSource::Cubemap(_) => Vec::new(),
        }
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(match &self.source {
            SfmSource::Run {
                ground_truth_frames,
            } => ground_truth_frames.iter().cloned().collect(),
            SfmSource::Cubemap(dir) => {
                let mut files = vec![dir.join("cameras.json")];
                for k in read_cubemap(dir)? {
                    files.extend(k.files);
                }
                files
            }
        })
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        match &self.source {
            SfmSource::Run {
                ground_truth_frames,
            } => {
                let ingested = ctx.ingested()?;
                let truth = match ground_truth_frames {
                    Some(p) => Some(crate::io::trajectory::read_tum(p)?),
                    None => None,
                };
                let truth = truth.as_deref().map(|t| Truth {
                    world_from_lidar: t,
                    lidar_from_cam: ingested.log.t_cam_lidar.inverse(),
                });
                run_into(
                    ctx.compute,
                    &ctx.stage_dir("cubemap"),
                    &frame_times(&ingested),
                    truth,
                    &self.params,
                    writer,
                )?;
            }
            SfmSource::Cubemap(dir) => {
                run_into(
                    ctx.compute,
                    dir,
                    &HashMap::new(),
                    None,
                    &self.params,
                    writer,
                )?;
            }
        }
        Ok(())
    }
}

/// The stage body into a writer the caller opened, then committed. When
/// no pair can initialise the model the failure is recorded in `stage.json`
/// and returned as an error.
pub fn run(
    compute: &Compute,
    cubemap_dir: &Path,
    times: &HashMap<String, i64>,
    truth: Option<Truth>,
    params: &SfmParams,
    mut writer: StageWriter,
) -> Result<(Option<Reconstruction>, StageRecord)> {
    let rec = run_into(compute, cubemap_dir, times, truth, params, &mut writer)?;
    let record = writer.commit(compute)?;
    Ok((rec, record))
}

/// The stage body. `times` maps frame names to timestamps (ns) when known.
/// None (and a recorded [`StageWriter::fail`]ure) when no pair can
/// initialise the model.
pub fn run_into(
    compute: &Compute,
    cubemap_dir: &Path,
    times: &HashMap<String, i64>,
    truth: Option<Truth>,
    params: &SfmParams,
    writer: &mut StageWriter,
) -> Result<Option<Reconstruction>> {
    let keyframes = read_cubemap(cubemap_dir)?;
    let face_size = keyframes[0].size;
    let orb = OrbParams {
        max_features: params.features_per_face(face_size),
        ..params.orb.clone()
    };
    writer.count("keyframes", keyframes.len());
    writer.count("features_per_face_budget", orb.max_features);
    writer.count("faces_total", 6 * keyframes.len());

    // Features on every face, lifted to bearings.
    let bar = crate::progress::bar(keyframes.len() as u64, "sfm features");
    let mut features: Vec<RigFeatures> = Vec::with_capacity(keyframes.len());
    for k in &keyframes {
        let faces = load_faces(k)?;
        features.push(extract_rig(compute, &faces, &orb)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    writer.count("features", features.iter().map(|f| f.len()).sum::<usize>());

    // Pairs, verified matches, tracks.
    let candidates = select_pairs(compute, &features, &params.matching)?;
    let bar = crate::progress::bar(candidates.len() as u64, "sfm matching");
    let mut pairs: Vec<VerifiedPair> = Vec::new();
    let mut pair_rows = Vec::new();
    let matched = match_candidates(compute, &features, &candidates, &params.matching)?;
    for (&c, matches) in candidates.iter().zip(&matched) {
        let verified = verify_pair(&features, c, matches, &params.matching)?;
        pair_rows.push(vec![
            c.0.to_string(),
            c.1.to_string(),
            c.2.to_string(),
            verified.as_ref().map_or(0, |v| v.candidates).to_string(),
            verified.as_ref().map_or(0, |v| v.matches.len()).to_string(),
        ]);
        pairs.extend(verified);
        bar.inc(1);
    }
    bar.finish_and_clear();
    writer.write_csv(
        "pairs.csv",
        &["a", "b", "loop_candidate", "matches", "inliers"],
        pair_rows,
    )?;
    writer.count("pairs_matched", candidates.len());
    writer.count("pairs_verified", pairs.len());
    writer.count(
        "loop_pairs_verified",
        pairs.iter().filter(|p| p.loop_pair).count(),
    );
    let counts: Vec<usize> = features.iter().map(|f| f.len()).collect();
    let tracks = tracks::build(&counts, &pairs);
    writer.count("tracks", tracks.tracks.len());
    writer.count("track_conflicts", tracks.conflicts);

    let textured: Vec<[bool; 6]> = features
        .iter()
        .map(|f| f.per_face.map(|n| n >= params.min_textured_keypoints))
        .collect();
    let textured_faces: usize = textured.iter().flatten().filter(|&&t| t).count();
    writer.count("textured_faces", textured_faces);

    let rec = match reconstruct(&features, &tracks, &pairs, face_size, &params.mapper) {
        Ok(rec) => rec,
        Err(failure) => {
            writer.count("registered_keyframes", 0);
            writer.count("registered_faces", 0);
            writer.count("sfm_rec_ratio", 0.0);
            writer.count("initialisation_failed", 1);
            writer.warn(format!("SfM could not initialise: {}", failure.0));
            writer.fail(failure.0);
            return Ok(None);
        }
    };
    writer.count("initialisation_failed", 0);
    let frames: Vec<String> = keyframes.iter().map(|k| k.frame.clone()).collect();
    report(
        writer, &rec, &features, &frames, &textured, face_size, params,
    )?;
    let registered: Vec<usize> = (0..rec.poses.len())
        .filter(|&k| rec.poses[k].is_some())
        .collect();

    // Poses: JSON always, TUM where timestamps are known.
    let rows: Vec<PoseRow> = registered
        .iter()
        .map(|&k| PoseRow {
            keyframe: k,
            frame: frames[k].clone(),
            timestamp_ns: times.get(&frames[k]).copied(),
            pose: rec.poses[k].expect("registered"),
        })
        .collect();
    writer.write(
        "poses.json",
        &serde_json::to_vec_pretty(&rows).expect("poses serialise"),
    )?;
    let timed: Vec<(i64, Se3)> = rows
        .iter()
        .filter_map(|r| r.timestamp_ns.map(|t| (t, r.pose.inverse())))
        .collect();
    if timed.len() == rows.len() {
        writer.write("trajectory.tum", to_tum(&timed).as_bytes())?;
    }

    // Accuracy against ground truth.
    if let Some(truth) = truth {
        match accuracy(&rows, &truth) {
            Some(a) => {
                writer.count(
                    "median_rotation_error_deg",
                    round(a.median_rotation_error_deg, 4),
                );
                writer.count("max_rotation_error_deg", round(a.max_rotation_error_deg, 4));
                writer.count("median_centre_error_m", round(a.median_centre_error_m, 4));
                writer.count("rmse_centre_error_m", round(a.rmse_centre_error_m, 4));
                writer.count("trajectory_length_m", round(a.trajectory_length_m, 3));
                writer.count("centre_error_percent", round(a.centre_error_percent, 3));
                writer.write(
                    "accuracy.json",
                    &serde_json::to_vec_pretty(&a).expect("accuracy serialises"),
                )?;
            }
            None => writer.warn(
                "ground truth given but the accuracy could not be computed \
                 (fewer than two registered keyframes with timestamps and ground truth, \
                 or a rig that did not move)",
            ),
        }
    }

    // The COLMAP dataset.
    let model = to_colmap(&rec, &features, &frames, face_size);
    model
        .validate()
        .map_err(|e| Error::Stage(format!("sfm: exported model is inconsistent: {e}")))?;
    write_model(writer, &model)?;
    let images = writer.dir().join("images");
    std::fs::create_dir_all(&images).map_err(|e| Error::io(&images, e))?;
    for &k in &registered {
        for (i, face) in Face::ALL.iter().enumerate() {
            let name = format!("{}_{}.png", frames[k], face.letter());
            let bytes = std::fs::read(&keyframes[k].files[i])
                .map_err(|e| Error::io(&keyframes[k].files[i], e))?;
            writer.write(&format!("images/{name}"), &bytes)?;
        }
    }
    let cloud = PointCloud {
        points: model
            .points
            .values()
            .map(|p| p.xyz.as_vec3().to_array())
            .collect(),
        intensity: None,
        time_offset_ns: None,
        rgb: Some(model.points.values().map(|p| p.rgb).collect()),
    };
    write_scan(&writer.dir().join("points.ply"), &cloud, ScanFormat::Ply)?;
    writer.record_output("points.ply");
    tracing::info!(
        registered = registered.len(),
        keyframes = keyframes.len(),
        points = rec.points.len(),
        "sfm done"
    );
    Ok(Some(rec))
}

/// One registered keyframe in `poses.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PoseRow {
    pub keyframe: usize,
    pub frame: String,
    pub timestamp_ns: Option<i64>,
    #[serde(rename = "T_rig_sfm")]
    pub pose: Se3,
}

fn accuracy(rows: &[PoseRow], truth: &Truth) -> Option<PoseAccuracy> {
    let mut pairs = Vec::new();
    let mut times = Vec::new();
    for r in rows {
        let Some(t) = r.timestamp_ns else { continue };
        let world_lidar = crate::io::trajectory::pose_at(truth.world_from_lidar, t)?;
        pairs.push((r.pose, world_lidar * truth.lidar_from_cam));
        times.push(t);
    }
    // Path length of the truth between the first and last keyframe, over
    // every ground-truth pose in between (not just the keyframes' chords).
    let (t0, t1) = (*times.iter().min()?, *times.iter().max()?);
    let mut along: Vec<glam::DVec3> = vec![
        (crate::io::trajectory::pose_at(truth.world_from_lidar, t0)? * truth.lidar_from_cam)
            .translation,
    ];
    for (t, p) in truth.world_from_lidar {
        if *t > t0 && *t < t1 {
            along.push((*p * truth.lidar_from_cam).translation);
        }
    }
    along.push(
        (crate::io::trajectory::pose_at(truth.world_from_lidar, t1)? * truth.lidar_from_cam)
            .translation,
    );
    let length: f64 = along.windows(2).map(|w| (w[1] - w[0]).length()).sum();
    evaluate(&pairs, length)
}

/// Per-face registration, reprojection statistics and failures into `writer`.
fn report(
    writer: &mut StageWriter,
    rec: &Reconstruction,
    features: &[RigFeatures],
    frames: &[String],
    textured: &[[bool; 6]],
    face_size: u32,
    params: &SfmParams,
) -> Result<()> {
    let mut observations = vec![[0usize; 6]; features.len()];
    for p in &rec.points {
        for &(k, f) in &p.observations {
            observations[k as usize][features[k as usize].face[f as usize] as usize] += 1;
        }
    }
    let mut face_rows = Vec::new();
    let (mut registered_faces, mut textured_registered) = (0usize, 0usize);
    for k in 0..features.len() {
        for (i, face) in Face::ALL.iter().enumerate() {
            let reg =
                rec.poses[k].is_some() && observations[k][i] >= params.mapper.min_face_observations;
            registered_faces += reg as usize;
            textured_registered += (reg && textured[k][i]) as usize;
            face_rows.push(vec![
                k.to_string(),
                frames[k].clone(),
                face.letter().to_string(),
                features[k].per_face[i].to_string(),
                observations[k][i].to_string(),
                textured[k][i].to_string(),
                reg.to_string(),
            ]);
        }
    }
    writer.write_csv(
        "faces.csv",
        &[
            "keyframe",
            "frame",
            "face",
            "keypoints",
            "observations",
            "textured",
            "registered",
        ],
        face_rows,
    )?;
    let n = features.len();
    let registered = rec.poses.iter().filter(|p| p.is_some()).count();
    let textured_total: usize = textured.iter().flatten().filter(|&&t| t).count();
    writer.count("registered_keyframes", registered);
    writer.count("registered_faces", registered_faces);
    writer.count(
        "sfm_rec_ratio",
        round(registered_faces as f64 / (6 * n) as f64, 4),
    );
    writer.count(
        "textured_registered_ratio",
        round(textured_registered as f64 / textured_total.max(1) as f64, 4),
    );
    writer.count("points", rec.points.len());
    let obs: usize = rec.points.iter().map(|p| p.observations.len()).sum();
    writer.count("observations", obs);
    writer.count(
        "mean_track_length",
        round(obs as f64 / rec.points.len().max(1) as f64, 3),
    );
    writer.count(
        "init_pair",
        format!("{}-{}", rec.init_pair.0, rec.init_pair.1),
    );
    writer.count("bundle_adjustments", rec.ba_runs);
    match &rec.final_ba {
        Some(ba) => {
            writer.count("final_ba_iterations", ba.iterations);
            writer.count("final_ba_failed", 0);
        }
        None => {
            writer.count("final_ba_failed", 1);
            writer.warn(
                "the final bundle adjustment failed: poses and points are unrefined (see the log)",
            );
        }
    }
    let mut errors = reprojection_errors(rec, features, face_size);
    errors.sort_by(f64::total_cmp);
    writer.count(
        "reprojection_error_mean_px",
        round(errors.iter().sum::<f64>() / errors.len().max(1) as f64, 4),
    );
    writer.count(
        "reprojection_error_median_px",
        round(percentile(&errors, 0.5), 4),
    );
    writer.count(
        "reprojection_error_p90_px",
        round(percentile(&errors, 0.9), 4),
    );
    writer.count(
        "reprojection_error_max_px",
        round(errors.last().copied().unwrap_or(f64::NAN), 4),
    );
    writer.count("failed_keyframes", rec.failures.len());
    let mut key_rows = Vec::new();
    for k in 0..n {
        let why = rec.failures.iter().find(|f| f.0 == k).map(|f| f.1.clone());
        if let Some(w) = &why {
            writer.warn(format!("keyframe {k} ({}) not registered: {w}", frames[k]));
        }
        key_rows.push(vec![
            k.to_string(),
            frames[k].clone(),
            features[k].len().to_string(),
            rec.poses[k].is_some().to_string(),
            rec.order
                .iter()
                .position(|&o| o == k)
                .map_or(String::new(), |p| p.to_string()),
            why.unwrap_or_default(),
        ]);
    }
    writer.write_csv(
        "keyframes.csv",
        &[
            "keyframe",
            "frame",
            "features",
            "registered",
            "registration_order",
            "failure",
        ],
        key_rows,
    )?;
    Ok(())
}

/// Reprojection error (px) of every observation of every point.
pub fn reprojection_errors(
    rec: &Reconstruction,
    features: &[RigFeatures],
    face_size: u32,
) -> Vec<f64> {
    use crate::sfm::bundle::{Observation, Problem};
    let k = crate::geometry::cubemap::FaceIntrinsics::new(face_size);
    let faces = crate::sfm::rig::face_from_rig();
    let mut slot = vec![usize::MAX; rec.poses.len()];
    let mut poses = Vec::new();
    for (i, p) in rec.poses.iter().enumerate() {
        if let Some(p) = p {
            slot[i] = poses.len();
            poses.push(*p);
        }
    }
    let mut observations = Vec::new();
    for (pi, p) in rec.points.iter().enumerate() {
        for &(kf, f) in &p.observations {
            let feat = &features[kf as usize];
            observations.push(Observation {
                pose: slot[kf as usize],
                point: pi,
                face_from_rig: faces[feat.face[f as usize] as usize],
                xy: crate::sfm::rig::normalised(&k, feat.pixel[f as usize]),
            });
        }
    }
    let problem = Problem {
        poses,
        points: rec.points.iter().map(|p| p.xyz).collect(),
        observations,
        focal_px: k.f,
    };
    residuals_px(&problem)
        .into_iter()
        .map(|r| r.map_or(f64::INFINITY, |r| r.length()))
        .collect()
}

/// `sparse/0/{cameras,images,points3D}.{bin,txt}` into the stage folder.
fn write_model(writer: &mut StageWriter, model: &crate::io::colmap::Model) -> Result<()> {
    let sparse = writer.dir().join("sparse").join("0");
    crate::io::colmap::write_binary(&sparse, model)?;
    crate::io::colmap::write_text(&sparse, model)?;
    for name in ["cameras", "images", "points3D"] {
        for ext in ["bin", "txt"] {
            writer.record_output(&format!("sparse/0/{name}.{ext}"));
        }
    }
    Ok(())
}

/// Frame name (the ERP file's stem, which names its faces) to timestamp.
pub fn frame_times(ingested: &crate::stages::ingest::IngestedLog) -> HashMap<String, i64> {
    ingested
        .log
        .frames
        .iter()
        .filter_map(|f| {
            let stem = f.path.file_stem()?.to_string_lossy().into_owned();
            Some((stem, f.timestamp_ns))
        })
        .collect()
}

/// The sfm stage as an import of an external COLMAP model (`omnisplat sfm
/// --import MODEL [--images DIR]`): the model's files and the images it
/// names are its inputs.
pub struct SfmImportStage {
    pub model: PathBuf,
    pub images: Option<PathBuf>,
}

impl Stage for SfmImportStage {
    fn name(&self) -> &'static str {
        "sfm"
    }

    fn parameters(&self) -> serde_json::Value {
        serde_json::json!({ "import": self.model, "images": self.images })
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        let mut files = Vec::new();
        for name in ["cameras", "images", "points3D"] {
            for ext in ["bin", "txt"] {
                let p = self.model.join(format!("{name}.{ext}"));
                if p.is_file() {
                    files.push(p);
                }
            }
        }
        if let Some(dir) = &self.images {
            // Missing images are left to the stage body, which names them.
            let model = crate::io::colmap::read(&self.model)?;
            files.extend(
                model
                    .images
                    .values()
                    .map(|i| dir.join(&i.name))
                    .filter(|p| p.is_file()),
            );
        }
        Ok(files)
    }

    fn run(&self, _ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        import_into(&self.model, self.images.as_deref(), writer)
    }
}

/// Bring an external SfM instead: read a COLMAP model (binary or text;
/// PINHOLE / SIMPLE_PINHOLE cameras only, other models are refused by
/// name), check its integrity, and write it as this stage's
/// `sparse/0` (both formats), with `images/` copied from `images` when
/// given (every image the model names must be there). Into a writer the
/// caller opened, then committed.
pub fn import(
    compute: &Compute,
    model_dir: &Path,
    images: Option<&Path>,
    mut writer: StageWriter,
) -> Result<StageRecord> {
    import_into(model_dir, images, &mut writer)?;
    writer.commit(compute)
}

/// The import's body.
fn import_into(model_dir: &Path, images: Option<&Path>, writer: &mut StageWriter) -> Result<()> {
    let model = crate::io::colmap::read(model_dir)?;
    model
        .validate()
        .map_err(|e| Error::bad_file(model_dir, format!("inconsistent COLMAP model: {e}")))?;
    if model.images.is_empty() {
        return Err(Error::bad_file(model_dir, "the COLMAP model has no images"));
    }
    let mut copies = Vec::new();
    if let Some(dir) = images {
        for image in model.images.values() {
            let src = dir.join(&image.name);
            if !src.is_file() {
                return Err(Error::bad_file(
                    &src,
                    format!("image {} of the model is missing", image.name),
                ));
            }
            copies.push((src, image.name.clone()));
        }
    }
    write_model(writer, &model)?;
    if !copies.is_empty() {
        let dir = writer.dir().join("images");
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    }
    for (src, name) in copies {
        let bytes = std::fs::read(&src).map_err(|e| Error::io(&src, e))?;
        writer.write(&format!("images/{name}"), &bytes)?;
    }
    writer.count("imported", 1);
    writer.count("cameras", model.cameras.len());
    writer.count("registered_images", model.images.len());
    writer.count("points", model.points.len());
    writer.count(
        "observations",
        model.points.values().map(|p| p.track.len()).sum::<usize>(),
    );
    Ok(())
}
