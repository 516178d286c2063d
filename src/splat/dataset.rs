//! A COLMAP PINHOLE dataset as the trainer reads it: `images/` plus
//! `sparse/0` (binary or text), the layout the original 3DGS, gsplat and
//! Brush train from and the one `omnisplat fuse` writes.
//!
//! Images may be downscaled by an integer factor (the original's `-r`):
//! an r×r box average, with the intrinsics divided by r, which is exact in
//! the pixel-centre convention (new pixel i's centre (i + ½) is the old
//! r·(i + ½)); a remainder of fewer than r pixels at the right or bottom is
//! cropped, which moves no pixel.
//!
//! The held-out split: with [`Split::Keyframe8`] (the default) views are
//! grouped by camera centre (the six faces of a cube-mapped keyframe share
//! one), groups ordered by their first image name, and every 8th group
//! from the first is held out whole, because holding out one face of a
//! keyframe whose other faces are trained on leaks its centre and its
//! borders. [`Split::Llff8`] is the original's every-8th image by name.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::io::colmap::{self, CameraModel};

use super::depth::{
    read_truth_png, sparse_depth, DepthIndex, DepthTarget, SparseDepthParams, DEPTH_FILE,
};
use super::types::Camera;

/// One posed image.
#[derive(Debug, Clone)]
pub struct View {
    pub name: String,
    pub camera: Camera,
    /// Interleaved RGB in [0, 1], `camera.width × camera.height`.
    pub image: Vec<f32>,
    /// Index of the view's camera-centre group (keyframe).
    pub group: usize,
    /// The LiDAR's sparse depth here ([`Dataset::attach_lidar_depth`]).
    pub depth: Option<DepthTarget>,
    /// Ground-truth depth, model units, 0 where none (a synthetic log's
    /// panoramas: [`Dataset::attach_truth_depth`]).
    pub truth_depth: Option<Vec<f32>>,
}

/// What [`Dataset::attach_lidar_depth`] gave the views.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LidarDepthSummary {
    pub points: u64,
    /// Points skipped for a non-finite coordinate.
    pub skipped: u64,
    pub views: u64,
    /// Target pixels over all pixels, mean over the views.
    pub coverage: f64,
    pub metres_per_unit: f64,
}

/// The images and the sparse points of a dataset folder.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    /// Sorted by image name.
    pub views: Vec<View>,
    pub points: Vec<[f32; 3]>,
    pub colours: Vec<[u8; 3]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub enum Split {
    /// Every 8th camera-centre group (keyframe) held out.
    #[default]
    Keyframe8,
    /// Every 8th image by name held out (the original 3DGS `--eval`).
    Llff8,
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Split, String> {
        match s {
            "keyframe8" => Ok(Split::Keyframe8),
            "llff8" => Ok(Split::Llff8),
            other => Err(format!("unknown split '{other}' (keyframe8 or llff8)")),
        }
    }
}

/// Which images of a dataset folder the trainer reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewCamera {
    /// The COLMAP model's PINHOLE images (`images/` + `sparse/0`): the cube
    /// faces of a fused run, or any pinhole capture.
    #[default]
    Pinhole,
    /// The panoramas (`panoramas/` + `panoramas.json`,
    /// [`super::erp_dataset`]), through the equirectangular camera.
    Erp,
}

impl std::str::FromStr for ViewCamera {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<ViewCamera, String> {
        match s {
            "pinhole" | "cube" => Ok(ViewCamera::Pinhole),
            "erp" | "equirect" => Ok(ViewCamera::Erp),
            other => Err(format!("unknown camera '{other}' (pinhole or erp)")),
        }
    }
}

impl Split {
    /// Whether the view at `index` (name order) of camera-centre group
    /// `group` is held out.
    pub fn holds_out(self, index: usize, group: usize) -> bool {
        match self {
            Split::Llff8 => index.is_multiple_of(HOLDOUT_EVERY),
            Split::Keyframe8 => group.is_multiple_of(HOLDOUT_EVERY),
        }
    }
}

/// Every 8th, from the first.
pub const HOLDOUT_EVERY: usize = 8;

/// Camera centres closer than this (relative to the scene's extent) are one group.
const SAME_CENTRE: f64 = 1e-6;

impl Dataset {
    /// The views of `dir` through `camera`: [`Dataset::load`] for pinhole
    /// images, [`super::erp_dataset::load`] (with its nadir crop) for
    /// panoramas.
    pub fn open(
        dir: &Path,
        camera: ViewCamera,
        downscale: u32,
        nadir_crop_deg: f32,
    ) -> Result<Dataset> {
        match camera {
            ViewCamera::Pinhole if nadir_crop_deg != 0.0 => Err(Error::InvalidArgument(
                "a nadir crop applies to panoramas (--camera erp), not to pinhole images".into(),
            )),
            ViewCamera::Pinhole => Dataset::load(dir, downscale),
            ViewCamera::Erp => super::erp_dataset::load(dir, downscale, nadir_crop_deg),
        }
    }

    /// Read `dir/sparse/0` and every image it names from `dir/images`,
    /// downscaled by `downscale` (≥ 1).
    pub fn load(dir: &Path, downscale: u32) -> Result<Dataset> {
        if downscale == 0 {
            return Err(Error::InvalidArgument(
                "downscale factor must be ≥ 1".into(),
            ));
        }
        let sparse = dir.join("sparse").join("0");
        if !sparse.is_dir() {
            return Err(Error::bad_file(
                dir,
                "not a COLMAP dataset: no sparse/0 folder",
            ));
        }
        let model = colmap::read(&sparse)?;
        model
            .validate()
            .map_err(|e| Error::bad_file(&sparse, format!("inconsistent model: {e}")))?;
        if model.images.is_empty() {
            return Err(Error::bad_file(
                &sparse,
                "the model has no registered images",
            ));
        }
        let mut images: Vec<&colmap::Image> = model.images.values().collect();
        images.sort_by(|a, b| a.name.cmp(&b.name));
        let centres: Vec<glam::DVec3> = images
            .iter()
            .map(|im| im.cam_from_world.inverse().translation)
            .collect();
        let groups = group_by_centre(&centres);
        let views: Vec<View> = images
            .par_iter()
            .zip(groups.par_iter())
            .map(|(im, &group)| {
                let cam = &model.cameras[&im.camera_id];
                let path = dir.join("images").join(&im.name);
                let camera = pinhole(cam, im, &sparse)?;
                let (camera, image) = read_view_image(&path, camera, downscale)?;
                Ok(View {
                    name: im.name.clone(),
                    camera,
                    image,
                    group,
                    depth: None,
                    truth_depth: None,
                })
            })
            .collect::<Result<_>>()?;
        let (points, colours) = model
            .points
            .values()
            .map(|p| (p.xyz.as_vec3().to_array(), p.rgb))
            .unzip();
        Ok(Dataset {
            root: dir.to_path_buf(),
            views,
            points,
            colours,
        })
    }

    /// The dataset's `depth.json`, or an error naming what is missing.
    fn depth_index(&self, what: &str) -> Result<DepthIndex> {
        DepthIndex::read(&self.root)?.ok_or_else(|| {
            Error::bad_file(
                self.root.join(DEPTH_FILE),
                format!(
                    "missing: {what} needs the dataset's depth index (fuse writes it when the \
                     alignment kept the LiDAR)"
                ),
            )
        })
    }

    /// Project the dataset's LiDAR points (`depth.json`'s `lidar`) into
    /// every view as its sparse depth target.
    pub fn attach_lidar_depth(&mut self, p: &SparseDepthParams) -> Result<LidarDepthSummary> {
        let index = self.depth_index("LiDAR depth supervision")?;
        let index_path = self.root.join(DEPTH_FILE);
        let lidar = index.lidar.as_ref().ok_or_else(|| {
            Error::bad_file(
                &index_path,
                "no lidar points: this dataset has no LiDAR depth",
            )
        })?;
        let path = self.root.join(&lidar.points);
        let scan = crate::io::pointcloud::read_scan(&path)?;
        if scan.dropped_non_finite > 0 {
            tracing::warn!(
                file = %path.display(),
                dropped = scan.dropped_non_finite,
                "LiDAR depth points with a non-finite coordinate were skipped"
            );
        }
        let points = scan.cloud.points;
        if points.is_empty() {
            return Err(Error::bad_file(
                &path,
                "no LiDAR points: nothing to supervise depth with",
            ));
        }
        let spacing = lidar.point_spacing;
        let mut coverage = 0.0;
        for v in &mut self.views {
            let t = sparse_depth(&points, &v.camera, spacing, p);
            coverage += t.count as f64 / v.camera.pixels().max(1) as f64;
            v.depth = Some(t);
        }
        Ok(LidarDepthSummary {
            points: points.len() as u64,
            skipped: scan.dropped_non_finite as u64,
            views: self.views.len() as u64,
            coverage: coverage / self.views.len().max(1) as f64,
            metres_per_unit: index.metres_per_unit,
        })
    }

    /// Ground-truth depth (`depth.json`'s `truth`, `depth_gt/<name>.png`)
    /// for every equirectangular view, downscaled as the images were; None
    /// when the dataset has no truth (any real log).
    pub fn attach_truth_depth(&mut self, downscale: u32) -> Result<Option<f64>> {
        let Some(index) = DepthIndex::read(&self.root)? else {
            return Ok(None);
        };
        let Some(truth) = &index.truth else {
            return Ok(None);
        };
        let dir = self.root.join(&truth.dir);
        for v in &mut self.views {
            if v.camera.model != crate::splat::types::CameraModel::Equirect {
                continue;
            }
            let path = dir.join(Path::new(&v.name).with_extension("png"));
            v.truth_depth = Some(read_truth_png(
                &path,
                v.camera.width,
                v.camera.height,
                downscale,
                index.metres_per_unit,
            )?);
        }
        Ok(Some(index.metres_per_unit))
    }

    /// A model unit in metres (`depth.json`), when the dataset says.
    pub fn metres_per_unit(&self) -> Result<Option<f64>> {
        Ok(DepthIndex::read(&self.root)?.map(|i| i.metres_per_unit))
    }

    /// (train, test) view indices.
    pub fn split(&self, split: Split) -> Result<(Vec<usize>, Vec<usize>)> {
        let held = |i: usize| split.holds_out(i, self.views[i].group);
        let (test, train): (Vec<usize>, Vec<usize>) = (0..self.views.len()).partition(|&i| held(i));
        if train.is_empty() {
            return Err(Error::bad_file(
                &self.root,
                format!(
                    "{} views in {} group(s): the {split:?} split leaves nothing to train on",
                    self.views.len(),
                    self.views.iter().map(|v| v.group + 1).max().unwrap_or(0)
                ),
            ));
        }
        Ok((train, test))
    }

    /// The original's "cameras extent": 1.1 × the largest distance of a
    /// camera centre from their mean, which scales the position learning rate.
    pub fn spatial_scale(&self) -> f32 {
        let centres: Vec<[f32; 3]> = self.views.iter().map(|v| v.camera.centre()).collect();
        let n = centres.len().max(1) as f32;
        let mut mean = [0.0f32; 3];
        for c in &centres {
            for k in 0..3 {
                mean[k] += c[k] / n;
            }
        }
        let radius = centres
            .iter()
            .map(|c| {
                ((c[0] - mean[0]).powi(2) + (c[1] - mean[1]).powi(2) + (c[2] - mean[2]).powi(2))
                    .sqrt()
            })
            .fold(0.0f32, f32::max);
        // A single camera (or all at one centre) still needs a scale.
        1.1 * if radius > 0.0 { radius } else { 1.0 }
    }
}

/// Group index per centre, groups numbered in order of first appearance.
fn group_by_centre(centres: &[glam::DVec3]) -> Vec<usize> {
    let extent = centres
        .iter()
        .flat_map(|a| centres.iter().map(move |b| (*a - *b).length()))
        .fold(0.0f64, f64::max)
        .max(1.0);
    let mut firsts: Vec<glam::DVec3> = Vec::new();
    centres
        .iter()
        .map(|c| {
            match firsts
                .iter()
                .position(|f| (*f - *c).length() <= SAME_CENTRE * extent)
            {
                Some(g) => g,
                None => {
                    firsts.push(*c);
                    firsts.len() - 1
                }
            }
        })
        .collect()
}

fn pinhole(cam: &colmap::Camera, im: &colmap::Image, sparse: &Path) -> Result<Camera> {
    let (fx, fy, cx, cy) = match cam.model {
        CameraModel::Pinhole => (cam.params[0], cam.params[1], cam.params[2], cam.params[3]),
        CameraModel::SimplePinhole => (cam.params[0], cam.params[0], cam.params[1], cam.params[2]),
    };
    if !(fx > 0.0
        && fy > 0.0
        && fx.is_finite()
        && fy.is_finite()
        && cx.is_finite()
        && cy.is_finite())
        || cam.width == 0
        || cam.height == 0
    {
        return Err(Error::bad_file(
            sparse,
            format!(
                "camera {} of image {}: bad intrinsics {:?}",
                cam.id, im.name, cam.params
            ),
        ));
    }
    let r = glam::DMat3::from_quat(im.cam_from_world.rotation);
    let t = im.cam_from_world.translation;
    if !(r.is_finite() && t.is_finite()) {
        return Err(Error::bad_file(
            sparse,
            format!("image {}: pose is not finite", im.name),
        ));
    }
    let (rotation, translation) = super::types::pose_f32(&im.cam_from_world);
    Ok(Camera {
        width: cam.width as u32,
        height: cam.height as u32,
        fx: fx as f32,
        fy: fy as f32,
        cx: cx as f32,
        cy: cy as f32,
        rotation,
        translation,
        model: super::types::CameraModel::Pinhole,
    })
}

/// Load an image, check its size against the camera, downscale both.
pub(super) fn read_view_image(path: &Path, camera: Camera, r: u32) -> Result<(Camera, Vec<f32>)> {
    let img = crate::io::image::load_image(path)?;
    if (img.width, img.height) != (camera.width, camera.height) {
        return Err(Error::bad_file(
            path,
            format!(
                "image is {}×{} but its camera says {}×{}",
                img.width, img.height, camera.width, camera.height
            ),
        ));
    }
    let (w, h) = (camera.width / r, camera.height / r);
    if w == 0 || h == 0 {
        return Err(Error::bad_file(
            path,
            format!(
                "downscaling {}×{} by {r} leaves no pixels",
                camera.width, camera.height
            ),
        ));
    }
    let mut out = vec![0.0f32; 3 * (w * h) as usize];
    let norm = 1.0 / (255.0 * (r * r) as f32);
    for y in 0..h {
        for x in 0..w {
            let mut sum = [0u32; 3];
            for dy in 0..r {
                for dx in 0..r {
                    let p = img.get(x * r + dx, y * r + dy);
                    for c in 0..3 {
                        sum[c] += p[c] as u32;
                    }
                }
            }
            let o = 3 * (y * w + x) as usize;
            for c in 0..3 {
                out[o + c] = sum[c] as f32 * norm;
            }
        }
    }
    let rf = r as f32;
    let camera = Camera {
        width: w,
        height: h,
        fx: camera.fx / rf,
        fy: camera.fy / rf,
        cx: camera.cx / rf,
        cy: camera.cy / rf,
        ..camera
    };
    Ok((camera, out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn faces_sharing_a_centre_form_one_group() {
        let c = [
            DVec3::ZERO,
            DVec3::ZERO,
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(1.0, 0.0, 1e-9),
            DVec3::ZERO,
            DVec3::new(2.0, 0.0, 0.0),
        ];
        assert_eq!(group_by_centre(&c), vec![0, 0, 1, 1, 0, 2]);
    }
}
