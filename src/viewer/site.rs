//! What the viewer serves: an allow-list from exact URL to content, built
//! once from the command line and never from a request.
//!
//! - the bundled page ([`super::assets`]);
//! - `/api/scene.json`, derived here ([`super::scene`]);
//! - the files named on the command line or found in the run folder:
//!   `/files/splat.ply` (the trained model) and `/files/init-<i>.ply` (init
//!   clouds). Each is served from the path it was found at only while that
//!   path still resolves to the same file it resolved to at start-up, so a
//!   file later swapped for a symlink to elsewhere is not followed; in a run
//!   folder a file that resolves outside the folder (a symlink out) is not
//!   served at all.
//!
//! For a run folder (`RUN/`): the trained model is the highest
//! `RUN/train/<variant>/point_cloud/iteration_<N>/point_cloud.ply`, of the
//! variant asked for, else the first `ours_n<N>` (smallest n), else
//! `vanilla`, else any other; its init cloud is `RUN/fuse/<variant>/init.ply`
//! (and vanilla's beside it, for comparison); the cameras come from
//! `RUN/fuse/<variant>/sparse/0`; the LiDAR trajectory from
//! `RUN/lidar-map/trajectory.tum`, placed in the model's frame with
//! `RUN/align/alignment.json`. A missing layer is a note on the page; a
//! corrupt camera model, trajectory or alignment is an error.
//!
//! A model file that can be read but is not a 3DGS splat (a plain point
//! cloud, missing 3DGS properties, no Gaussians, a truncated body, not a
//! PLY at all) does not stop the viewer: it is logged, not served, and the
//! page names the file and the problem ([`Scene::error`], also written into
//! the page itself); a run's other layers still show. An init cloud like
//! that is a note and is not served. A path that cannot be read at all
//! stays an error at start-up.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::gaussian_ply::{read_gaussian_ply, GaussianCloud};
use crate::stages::fuse::VANILLA;

use super::assets;
use super::scene::{self, CloudLayer, Scene, SplatLayer, TrajectoryLayer};

/// URL of the trained splat.
pub const SPLAT_URL: &str = "/files/splat.ply";
/// URL of the derived scene description.
pub const SCENE_URL: &str = "/api/scene.json";
/// The page's URLs: served from the site, which may name a model it
/// cannot show in the page ([`assets::index_with_model_error`]).
const INDEX_URLS: [&str; 2] = ["/", "/index.html"];
/// Longest problem quoted on the page: a broken header line is quoted
/// from the file, and a file's first line can be as long as the file.
const PROBLEM_CHARS: usize = 300;

/// A file on the allow-list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServedFile {
    /// The path as named or found.
    pub path: PathBuf,
    /// What it resolved to at start-up.
    pub canonical: PathBuf,
}

impl ServedFile {
    fn new(path: &Path) -> Result<ServedFile> {
        let canonical = std::fs::canonicalize(path).map_err(|e| Error::io(path, e))?;
        Ok(ServedFile {
            path: path.to_path_buf(),
            canonical,
        })
    }

    /// The file to open now, if the path still resolves where it did and
    /// is a regular file.
    pub fn current(&self) -> Option<&Path> {
        let now = std::fs::canonicalize(&self.path).ok()?;
        (now == self.canonical && now.is_file()).then_some(self.canonical.as_path())
    }
}

/// What one allowed URL answers with.
#[derive(Debug, Clone, Copy)]
pub enum Content<'a> {
    Bytes {
        content_type: &'static str,
        bytes: &'a [u8],
    },
    File(&'a ServedFile),
}

/// The allow-list and the scene it describes.
#[derive(Debug, Clone)]
pub struct Site {
    scene: Scene,
    scene_json: Vec<u8>,
    index: Vec<u8>,
    files: BTreeMap<String, ServedFile>,
}

impl Site {
    /// A run folder or a 3DGS PLY; `variant` picks the run's trained model.
    pub fn open(input: &Path, variant: Option<&str>) -> Result<Site> {
        let meta = std::fs::metadata(input).map_err(|e| {
            Error::bad_file(
                input,
                format!("cannot open ({e}): expected a run folder or a 3DGS PLY"),
            )
        })?;
        if meta.is_dir() {
            Site::open_run(input, variant)
        } else {
            if variant.is_some() {
                return Err(Error::InvalidArgument(format!(
                    "--variant picks a model in a run folder, but {} is a file",
                    input.display()
                )));
            }
            Site::open_ply(input)
        }
    }

    fn open_ply(path: &Path) -> Result<Site> {
        let served = ServedFile::new(path)?;
        let mut files = BTreeMap::new();
        let (splat, error, bounds) = match read_splat(path)? {
            Ok(cloud) => {
                files.insert(SPLAT_URL.to_string(), served);
                (Some(splat_layer(&cloud)), None, scene::bounds(&cloud.means))
            }
            Err(problem) => (None, Some(not_a_splat(path, &problem)), scene::bounds(&[])),
        };
        let scene = Scene {
            title: path.display().to_string(),
            splat,
            error,
            init_clouds: vec![],
            cameras: vec![],
            frustum_depth: 0.0,
            trajectory: None,
            bounds,
            up: [0.0, -1.0, 0.0],
            notes: vec![],
        };
        Site::new(scene, files)
    }

    fn open_run(run: &Path, variant: Option<&str>) -> Result<Site> {
        let run_canonical = std::fs::canonicalize(run).map_err(|e| Error::io(run, e))?;
        let train = run.join("train");
        if !train.is_dir() {
            return Err(Error::bad_file(
                run,
                "no trained model: the run has no train/ stage folder (train it with \
                 `omnisplat run`, or view a PLY)",
            ));
        }
        let (variant, model_path) = pick_model(&train, variant)?;
        // A file of the run reached through a symlink to elsewhere is not
        // the run's: refused for the model, left out for the other layers.
        let inside = |f: &ServedFile| f.canonical.starts_with(&run_canonical);
        let model = ServedFile::new(&model_path)?;
        if !inside(&model) {
            return Err(Error::bad_file(
                &model_path,
                format!(
                    "resolves to {}, outside the run folder: the viewer serves only the run's own files \
                     (pass the PLY itself to view it)",
                    model.canonical.display()
                ),
            ));
        }
        let cloud = read_splat(&model_path)?;
        let iteration = model_path
            .parent()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut notes = Vec::new();
        let mut files = BTreeMap::new();
        // A model that is not a 3DGS splat is not served: the page says
        // why instead of fetching it.
        let (splat, error) = match &cloud {
            Ok(c) => {
                files.insert(SPLAT_URL.to_string(), model);
                (Some(splat_layer(c)), None)
            }
            Err(problem) => (None, Some(not_a_splat(&model_path, problem))),
        };
        // Where the bounds come from without a model: the init clouds,
        // else the cameras (gathered only then).
        let mut other_means: Vec<[f32; 3]> = Vec::new();

        // Init clouds: the variant's, then vanilla's to compare with.
        let fuse = run.join("fuse");
        let mut init_clouds = Vec::new();
        let mut init_variants = vec![variant.clone()];
        if variant != VANILLA {
            init_variants.push(VANILLA.to_string());
        }
        for v in &init_variants {
            let path = fuse.join(v).join("init.ply");
            if !path.is_file() {
                notes.push(format!(
                    "no init cloud for {v}: {} is missing",
                    path.display()
                ));
                continue;
            }
            let served = ServedFile::new(&path)?;
            if !inside(&served) {
                notes.push(format!(
                    "init cloud {} not served: it resolves outside the run folder",
                    path.display()
                ));
                continue;
            }
            let count = match read_splat(&path)? {
                Ok(init) => {
                    if cloud.is_err() {
                        other_means.extend_from_slice(&init.means);
                    }
                    init.len()
                }
                Err(problem) => {
                    notes.push(format!(
                        "init cloud {v} not shown: {} is not a 3DGS splat: {}",
                        path.display(),
                        clip(&problem)
                    ));
                    continue;
                }
            };
            let url = format!("/files/init-{}.ply", init_clouds.len());
            init_clouds.push(CloudLayer {
                label: v.clone(),
                url: url.clone(),
                count,
            });
            files.insert(url, served);
        }

        let sparse = fuse.join(&variant).join("sparse").join("0");
        let cameras = if sparse.is_dir() {
            scene::camera_views(&crate::io::colmap::read(&sparse)?)
        } else {
            notes.push(format!("no camera frusta: {} is missing", sparse.display()));
            vec![]
        };

        let trajectory = run_trajectory(run, &mut notes)?;
        let bounds = match &cloud {
            Ok(c) => scene::bounds(&c.means),
            Err(_) => {
                if other_means.is_empty() {
                    other_means.extend(cameras.iter().map(|c| c.position.map(|x| x as f32)));
                }
                scene::bounds(&other_means)
            }
        };
        let scene = Scene {
            title: format!("{} ({variant}, {iteration})", run.display()),
            splat,
            error,
            init_clouds,
            frustum_depth: scene::FRUSTUM_FRACTION * bounds.radius,
            up: scene::scene_up(&cameras),
            cameras,
            trajectory,
            bounds,
            notes,
        };
        for note in &scene.notes {
            tracing::warn!("{note}");
        }
        Site::new(scene, files)
    }

    fn new(scene: Scene, files: BTreeMap<String, ServedFile>) -> Result<Site> {
        let scene_json = serde_json::to_vec(&scene)
            .map_err(|e| Error::InvalidArgument(format!("scene description: {e}")))?;
        let index = match &scene.error {
            Some(error) => {
                tracing::warn!("{error}");
                assets::index_with_model_error(error)
            }
            None => assets::INDEX.to_vec(),
        };
        Ok(Site {
            scene,
            scene_json,
            index,
            files,
        })
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Every served file: URL and path.
    pub fn files(&self) -> impl Iterator<Item = (&str, &ServedFile)> {
        self.files.iter().map(|(u, f)| (u.as_str(), f))
    }

    /// The content of an allowed URL path (exact match), None otherwise.
    pub fn lookup(&self, path: &str) -> Option<Content<'_>> {
        if path == SCENE_URL {
            return Some(Content::Bytes {
                content_type: "application/json",
                bytes: &self.scene_json,
            });
        }
        if INDEX_URLS.contains(&path) {
            return Some(Content::Bytes {
                content_type: assets::HTML,
                bytes: &self.index,
            });
        }
        if let Some(a) = assets::find(path) {
            return Some(Content::Bytes {
                content_type: a.content_type,
                bytes: a.bytes,
            });
        }
        self.files.get(path).map(Content::File)
    }
}

fn splat_layer(cloud: &GaussianCloud) -> SplatLayer {
    SplatLayer {
        url: SPLAT_URL.to_string(),
        count: cloud.len(),
        sh_degree: cloud.sh_degree,
    }
}

/// A 3DGS PLY with at least one Gaussian, or (inner `Err`) why the file,
/// which could be read, is not one. A file that cannot be read is an
/// error.
fn read_splat(path: &Path) -> Result<std::result::Result<GaussianCloud, String>> {
    let problem = match read_gaussian_ply(path) {
        Ok(cloud) => match cloud.validate() {
            Ok(()) if cloud.is_empty() => "it holds no Gaussians (an empty vertex element)".into(),
            Ok(()) => return Ok(Ok(cloud)),
            Err(e) => e,
        },
        // The reader names the file; the problem is what the page needs.
        Err(Error::BadFile { problem, .. }) => problem,
        Err(e) => return Err(e),
    };
    Ok(Err(problem))
}

/// What the log and the page say about a model that is not a 3DGS splat.
fn not_a_splat(path: &Path, problem: &str) -> String {
    format!(
        "{} is not a 3DGS splat: {}. The viewer renders the PLY that `omnisplat train` writes \
         (x y z, f_dc_0..2, f_rest_*, opacity, scale_0..2, rot_0..3), so there is no model to show.",
        path.display(),
        clip(problem)
    )
}

/// `problem` cut to [`PROBLEM_CHARS`] characters.
fn clip(problem: &str) -> String {
    let mut chars = problem.chars();
    let mut out: String = chars.by_ref().take(PROBLEM_CHARS).collect();
    if chars.next().is_some() {
        out.push('…');
    }
    out
}

/// The variant to show and its model file.
fn pick_model(train: &Path, asked: Option<&str>) -> Result<(String, PathBuf)> {
    let mut trained: Vec<String> = std::fs::read_dir(train)
        .map_err(|e| Error::io(train, e))?
        .filter_map(|e| {
            let e = e.ok()?;
            let name = e.file_name().to_str()?.to_string();
            e.path().join("point_cloud").is_dir().then_some(name)
        })
        .collect();
    // ours_n<N> by n, then vanilla, then the rest by name.
    let rank = |v: &String| -> (u8, u64, String) {
        match v.strip_prefix("ours_n").and_then(|n| n.parse::<u64>().ok()) {
            Some(n) => (0, n, v.clone()),
            None if v == VANILLA => (1, 0, v.clone()),
            None => (2, 0, v.clone()),
        }
    };
    trained.sort_by_key(rank);
    let variant = match asked {
        Some(v) if trained.iter().any(|t| t == v) => v.to_string(),
        Some(v) => {
            return Err(Error::bad_file(
                train,
                format!(
                    "no trained variant {v} (trained: {})",
                    if trained.is_empty() {
                        "none".to_string()
                    } else {
                        trained.join(", ")
                    }
                ),
            ))
        }
        None => trained.first().cloned().ok_or_else(|| {
            Error::bad_file(
                train,
                "no trained model (no <variant>/point_cloud/iteration_<N>/point_cloud.ply)",
            )
        })?,
    };
    let path = crate::stages::train::model_file(&train.join(&variant))?;
    if !path.is_file() {
        return Err(Error::bad_file(&path, "the trained model is missing"));
    }
    Ok((variant, path))
}

/// The LiDAR trajectory in the model's frame, or a note saying why not.
fn run_trajectory(run: &Path, notes: &mut Vec<String>) -> Result<Option<TrajectoryLayer>> {
    let tum = run.join("lidar-map").join("trajectory.tum");
    let align = run.join("align");
    if !tum.is_file() {
        notes.push(format!("no LiDAR trajectory: {} is missing", tum.display()));
        return Ok(None);
    }
    let alignment_file = align.join(crate::align::gate::ALIGNMENT_FILE);
    if !alignment_file.is_file() {
        notes.push(format!(
            "no LiDAR trajectory: {} is missing, so it cannot be placed in the model's frame",
            alignment_file.display()
        ));
        return Ok(None);
    }
    let poses = crate::io::trajectory::read_tum(&tum)?;
    let alignment = crate::align::gate::read_alignment(&align)?;
    let mut label = "LiDAR trajectory".to_string();
    if !alignment.lidar_reinforcement {
        label.push_str(" (placed by the trajectory similarity: the gate kept LiDAR out)");
    }
    Ok(Some(TrajectoryLayer {
        label,
        points: scene::trajectory_in_model(&poses, &alignment.world_from_sfm),
    }))
}
