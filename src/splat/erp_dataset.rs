//! The panorama dataset: the keyframes' equirectangular images with their
//! rig poses, for training on the panoramas themselves
//! (`omnisplat train --camera erp`) instead of their cube faces.
//!
//! Layout, beside a COLMAP dataset folder (what `omnisplat fuse` writes in
//! every variant):
//!
//! - `panoramas/<frame>.png`: the ERP images, as the log holds them;
//! - `panoramas.json`: one entry per image, its size and its pose
//!   `cam_from_world` (the panorama frame of CONVENTIONS.md from the
//!   model's world, COLMAP's direction: `rotation_wxyz` + `translation`);
//! - `sparse/0/points3D.bin` (and `init.ply`), shared with the cube-face
//!   dataset: the same Gaussians start either training.
//!
//! Why our own JSON and not a COLMAP model: COLMAP has no equirectangular
//! camera model (its readers, and so every 3DGS trainer that loads
//! `cameras.bin`, refuse an unknown model id), and an ERP camera has no
//! intrinsics to store anyway: the pixel ↔ ray map is fixed by the image
//! size (CONVENTIONS.md, "ERP pixel ↔ ray"). nerfstudio's `transforms.json`
//! has an `EQUIRECTANGULAR` camera but stores camera-to-world poses in
//! OpenGL axes (y up, z back); keeping COLMAP's `cam_from_world` in the
//! panorama frame means the poses read exactly as the cube faces' do, and a
//! face's pose is the panorama's turned by the face's fixed rotation.
//!
//! The held-out split groups each panorama alone, in name order, so
//! [`Split::Keyframe8`] holds out the same keyframes as on the cube faces
//! (whose six faces of a keyframe form one group), and the two trainings
//! are scored on the same frames.

use std::path::{Component, Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::io::colmap;

use super::dataset::{read_view_image, Dataset, View};
use super::types::{pose_f32, Camera};

/// The index file of a panorama dataset.
pub const PANORAMAS_FILE: &str = "panoramas.json";
/// The folder of its images.
pub const PANORAMAS_DIR: &str = "panoramas";
/// `format` of [`PANORAMAS_FILE`].
pub const FORMAT: &str = "omnisplat-panoramas";
/// `version` of [`PANORAMAS_FILE`].
pub const VERSION: u32 = 1;
/// `camera_model` of [`PANORAMAS_FILE`].
pub const CAMERA_MODEL: &str = "EQUIRECTANGULAR";

/// [`PANORAMAS_FILE`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Panoramas {
    pub format: String,
    pub version: u32,
    pub camera_model: String,
    pub frames: Vec<Panorama>,
}

/// One posed panorama.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Panorama {
    /// The file under `panoramas/`.
    pub name: String,
    /// The log's frame it came from (`ingest/log.json`'s index).
    pub frame: u64,
    pub timestamp_ns: Option<i64>,
    pub width: u32,
    pub height: u32,
    /// The panorama frame from the model's world.
    pub cam_from_world: Se3,
}

impl Panoramas {
    pub fn new(mut frames: Vec<Panorama>) -> Panoramas {
        frames.sort_by(|a, b| a.name.cmp(&b.name));
        Panoramas {
            format: FORMAT.into(),
            version: VERSION,
            camera_model: CAMERA_MODEL.into(),
            frames,
        }
    }

    /// Read and check `dir/panoramas.json`.
    pub fn read(dir: &Path) -> Result<Panoramas> {
        let path = dir.join(PANORAMAS_FILE);
        let bytes = std::fs::read(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::bad_file(
                &path,
                "missing: not a panorama dataset (omnisplat fuse writes one beside each \
                 cube-face dataset)",
            ),
            _ => Error::io(&path, e),
        })?;
        let set: Panoramas = serde_json::from_slice(&bytes)
            .map_err(|e| Error::bad_file(&path, format!("not a panorama index: {e}")))?;
        if set.format != FORMAT || set.version != VERSION || set.camera_model != CAMERA_MODEL {
            return Err(Error::bad_file(
                &path,
                format!(
                    "format {} v{} with camera {}: expected {FORMAT} v{VERSION} with {CAMERA_MODEL}",
                    set.format, set.version, set.camera_model
                ),
            ));
        }
        if set.frames.is_empty() {
            return Err(Error::bad_file(&path, "the index lists no panoramas"));
        }
        for f in &set.frames {
            let p = Path::new(&f.name);
            if f.name.is_empty() || !p.components().all(|c| matches!(c, Component::Normal(_))) {
                return Err(Error::bad_file(
                    &path,
                    format!("panorama name '{}' is not a file inside panoramas/", f.name),
                ));
            }
            check_size(&path, &f.name, f.width, f.height)?;
            let (q, t) = (f.cam_from_world.rotation, f.cam_from_world.translation);
            if !(q.is_finite() && t.is_finite()) || (q.length() - 1.0).abs() > 1e-6 {
                return Err(Error::bad_file(
                    &path,
                    format!(
                        "panorama {}: the pose is not finite or its quaternion is not unit",
                        f.name
                    ),
                ));
            }
        }
        Ok(set)
    }

    /// The JSON bytes of the index.
    pub fn to_json(&self) -> Vec<u8> {
        let mut bytes = serde_json::to_vec_pretty(self).expect("the panorama index serialises");
        bytes.push(b'\n');
        bytes
    }

    /// The image files, in index order.
    pub fn image_paths(&self, dir: &Path) -> Vec<PathBuf> {
        self.frames
            .iter()
            .map(|f| dir.join(PANORAMAS_DIR).join(&f.name))
            .collect()
    }
}

/// An error unless `width` x `height` is a 2:1 panorama.
fn check_size(file: &Path, name: &str, width: u32, height: u32) -> Result<()> {
    if height == 0 || width as u64 != 2 * height as u64 {
        return Err(Error::bad_file(
            file,
            format!(
                "panorama {name} is {width}x{height}: an equirectangular image is twice as wide \
                 as it is high (2:1)"
            ),
        ));
    }
    Ok(())
}

/// The rows of an `height`-row panorama kept above a nadir crop of
/// `crop_deg` degrees (0 keeps all; the sphere's bottom `crop_deg` of its
/// 180° are dropped, rounded to whole rows).
pub fn rows_above_nadir(height: u32, crop_deg: f32) -> u32 {
    let keep = (180.0 - crop_deg as f64) / 180.0 * height as f64;
    (keep.round() as u32).min(height)
}

/// Read the panorama dataset `dir`: every panorama, box-downscaled by
/// `downscale` (which must divide its size, so that the columns still
/// span 360°), cropped `nadir_crop_deg` above the nadir (0 ≤ · < 90:
/// the vehicle or mount below a roof rig), and the points of
/// `dir/sparse/0` when it has a model (else none: the init then comes
/// from `init.ply` or a PLY given).
pub fn load(dir: &Path, downscale: u32, nadir_crop_deg: f32) -> Result<Dataset> {
    load_where(dir, downscale, nadir_crop_deg, &|_| true)
}

/// [`load`] of only the panoramas whose index (in name order) `keep`
/// accepts; each view's group is still its index in the whole list, so
/// the held-out rule of [`Dataset::split`] picks the same frames in both.
pub fn load_where(
    dir: &Path,
    downscale: u32,
    nadir_crop_deg: f32,
    keep: &(dyn Fn(usize) -> bool + Sync),
) -> Result<Dataset> {
    if downscale == 0 {
        return Err(Error::InvalidArgument(
            "downscale factor must be ≥ 1".into(),
        ));
    }
    if !(0.0..90.0).contains(&nadir_crop_deg) {
        return Err(Error::InvalidArgument(format!(
            "nadir crop of {nadir_crop_deg}°: it must be at least 0 and under 90"
        )));
    }
    let set = Panoramas::read(dir)?;
    let index = dir.join(PANORAMAS_FILE);
    let paths = set.image_paths(dir);
    let views: Vec<View> = set
        .frames
        .par_iter()
        .zip(paths.par_iter())
        .enumerate()
        .filter(|(group, _)| keep(*group))
        .map(|(group, (f, path))| {
            if !f.width.is_multiple_of(downscale) || !f.height.is_multiple_of(downscale) {
                return Err(Error::bad_file(
                    path,
                    format!(
                        "a {}x{} panorama cannot be downscaled by {downscale}: the factor must \
                         divide both sizes, or the columns would no longer span 360°",
                        f.width, f.height
                    ),
                ));
            }
            let (rotation, translation) = pose_f32(&f.cam_from_world);
            let full = Camera::equirect(f.height, rotation, translation);
            let (full, mut image) = read_view_image(path, full, downscale)?;
            let rows = rows_above_nadir(full.height, nadir_crop_deg);
            if rows == 0 {
                return Err(Error::bad_file(
                    path,
                    format!("a nadir crop of {nadir_crop_deg}° leaves no rows"),
                ));
            }
            image.truncate(3 * (full.width * rows) as usize);
            let camera =
                Camera::equirect_cropped(full.width, rows, full.rotation, full.translation);
            Ok(View {
                name: f.name.clone(),
                camera,
                image,
                group,
                depth: None,
                truth_depth: None,
            })
        })
        .collect::<Result<_>>()?;
    let sparse = dir.join("sparse").join("0");
    let (points, colours) = if sparse.is_dir() {
        let model = colmap::read(&sparse)?;
        model
            .points
            .values()
            .map(|p| (p.xyz.as_vec3().to_array(), p.rgb))
            .unzip()
    } else {
        tracing::info!(
            "{}: no sparse/0 beside the panoramas; the init must come from init.ply or --init",
            index.display()
        );
        (Vec::new(), Vec::new())
    };
    Ok(Dataset {
        root: dir.to_path_buf(),
        views,
        points,
        colours,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nadir_crop_keeps_the_rows_above_it() {
        assert_eq!(rows_above_nadir(512, 0.0), 512);
        assert_eq!(rows_above_nadir(512, 45.0), 384);
        assert_eq!(rows_above_nadir(180, 30.0), 150);
        assert_eq!(rows_above_nadir(100, 89.99), 50);
    }
}
