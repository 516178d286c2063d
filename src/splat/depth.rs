//! Depth for training and evaluation: the LiDAR points a fused dataset
//! carries (`lidar_depth.ply`, in the model's frame) made into a sparse
//! depth target per view, and the ground-truth depth of a synthetic log's
//! panoramas (`depth_gt/`), both described by the dataset's `depth.json`:
//!
//! ```json
//! { "format": "omnisplat-depth", "version": 1, "metres_per_unit": 0.98,
//!   "lidar": { "points": "lidar_depth.ply", "point_spacing": 0.051, "points_count": 1225374 },
//!   "truth": { "dir": "depth_gt", "units": "mm" } }
//! ```
//!
//! `metres_per_unit` is the scale of the alignment (`world_from_sfm`): a
//! model unit in metres. Depths are the camera's own: `z` for a pinhole
//! view, the distance for a panorama, in model units.
//!
//! **Sparse targets.** Every LiDAR point is projected into the view; the
//! question is which are visible. The map was aggregated from every sweep,
//! so it holds the far side of walls the view cannot see, and its points
//! are sparse enough near the camera for far points to fall between them.
//! A point is taken to cover a disc of `footprint × point_spacing` (the
//! map's voxel, its sampling) seen at its depth: `footprint · spacing /
//! (depth · pixel angle)` pixels, at most `MAX_RADIUS`. Pass one stamps
//! every point's disc into a z-buffer of the nearest depth; pass two keeps
//! a point at its own pixel when it is within `tolerance` (relative) of
//! that buffer, the nearest such point per pixel. A point behind a wall is
//! then hidden by the wall's discs even where the wall's points are sparse,
//! and a surface seen at a grazing angle keeps its own points (its discs'
//! depths are its own, within the tolerance). Both passes take minima, so
//! the result does not depend on the order or the threads.

use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kernels::splat_project_fwd::CameraF64;
use crate::splat::types::{Camera, CameraModel};

/// The dataset's depth index.
pub const DEPTH_FILE: &str = "depth.json";
pub const DEPTH_FORMAT: &str = "omnisplat-depth";
pub const DEPTH_VERSION: u32 = 1;
/// The LiDAR points in the model's frame (binary PLY, float x y z).
pub const LIDAR_POINTS_FILE: &str = "lidar_depth.ply";
/// Ground-truth depth of the panoramas: 16-bit PNG, millimetres of
/// distance, 0 where there is none (sky).
pub const TRUTH_DIR: &str = "depth_gt";
/// The largest disc a point stamps, in pixels (radius).
pub const MAX_RADIUS: i64 = 8;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarPoints {
    pub points: String,
    /// The map's sampling (its voxel), model units.
    pub point_spacing: f64,
    pub points_count: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthDepth {
    pub dir: String,
    pub units: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthIndex {
    pub format: String,
    pub version: u32,
    pub metres_per_unit: f64,
    pub lidar: Option<LidarPoints>,
    pub truth: Option<TruthDepth>,
}

impl DepthIndex {
    pub fn new(metres_per_unit: f64, lidar: Option<LidarPoints>, truth: bool) -> DepthIndex {
        DepthIndex {
            format: DEPTH_FORMAT.into(),
            version: DEPTH_VERSION,
            metres_per_unit,
            lidar,
            truth: truth.then(|| TruthDepth {
                dir: TRUTH_DIR.into(),
                units: "mm".into(),
            }),
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        let mut v = serde_json::to_vec_pretty(self).expect("depth index serialises");
        v.push(b'\n');
        v
    }

    /// `dir/depth.json`, or None when the dataset has none.
    pub fn read(dir: &Path) -> Result<Option<DepthIndex>> {
        let path = dir.join(DEPTH_FILE);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        let index: DepthIndex = serde_json::from_slice(&bytes)
            .map_err(|e| Error::bad_file(&path, format!("not a depth index: {e}")))?;
        if index.format != DEPTH_FORMAT || index.version != DEPTH_VERSION {
            return Err(Error::bad_file(
                &path,
                format!(
                    "format {} version {}: this build reads {DEPTH_FORMAT} version {DEPTH_VERSION}",
                    index.format, index.version
                ),
            ));
        }
        if !(index.metres_per_unit.is_finite() && index.metres_per_unit > 0.0) {
            return Err(Error::bad_file(
                &path,
                format!("metres_per_unit {} must be > 0", index.metres_per_unit),
            ));
        }
        if let Some(l) = &index.lidar {
            if !(l.point_spacing.is_finite() && l.point_spacing > 0.0) {
                return Err(Error::bad_file(
                    &path,
                    format!("lidar point_spacing {} must be > 0", l.point_spacing),
                ));
            }
        }
        Ok(Some(index))
    }
}

/// A view's sparse depth: one value a pixel (0: none), camera depth in
/// model units.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthTarget {
    pub values: Vec<f32>,
    /// Pixels with a depth.
    pub count: u64,
}

/// How points become a view's target (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SparseDepthParams {
    /// A point's disc, in point spacings (diameter).
    pub footprint: f64,
    /// A point is visible within this of the nearest disc (relative).
    pub tolerance: f64,
}

impl Default for SparseDepthParams {
    fn default() -> Self {
        SparseDepthParams {
            footprint: 1.5,
            tolerance: 0.03,
        }
    }
}

fn atomic_min(cell: &AtomicU32, depth: f32) {
    // Positive floats order as their bits.
    cell.fetch_min(depth.to_bits(), Ordering::Relaxed);
}

/// The sparse depth of `points` (model frame) seen by `cam`; `spacing` is
/// the cloud's sampling in model units.
pub fn sparse_depth(
    points: &[[f32; 3]],
    cam: &Camera,
    spacing: f64,
    p: &SparseDepthParams,
) -> DepthTarget {
    let (w, h) = (cam.width as i64, cam.height as i64);
    let n = (w * h) as usize;
    let c = CameraF64::new(cam);
    let pixel_angle = match cam.model {
        CameraModel::Pinhole => 1.0 / (cam.fx.max(cam.fy) as f64),
        CameraModel::Equirect => std::f64::consts::TAU / cam.width as f64,
    };
    let wraps = cam.model == CameraModel::Equirect;
    // Each point: (own pixel, depth, disc radius in pixels).
    let placed: Vec<(i64, i64, f32, i64)> = points
        .par_iter()
        .filter_map(|q| {
            let q = q.map(|x| x as f64);
            let r = &c.rotation;
            let t: [f64; 3] = std::array::from_fn(|i| {
                r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2] + c.translation[i]
            });
            if !c.in_range(t) {
                return None;
            }
            let depth = c.depth(t);
            let px = c.pixel(t);
            let (x, y) = (px[0].floor(), px[1].floor());
            if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64) {
                return None;
            }
            let radius = 0.5 * p.footprint * spacing / (depth * pixel_angle);
            let radius = (radius - 0.5).ceil().clamp(0.0, MAX_RADIUS as f64) as i64;
            Some((x as i64, y as i64, depth as f32, radius))
        })
        .collect();
    let nearest: Vec<AtomicU32> = (0..n).map(|_| AtomicU32::new(u32::MAX)).collect();
    placed.par_iter().for_each(|&(x, y, d, radius)| {
        for dy in -radius..=radius {
            let yy = y + dy;
            if yy < 0 || yy >= h {
                continue;
            }
            for dx in -radius..=radius {
                if dx * dx + dy * dy > radius * radius + radius {
                    continue;
                }
                let mut xx = x + dx;
                if wraps {
                    xx = xx.rem_euclid(w);
                } else if xx < 0 || xx >= w {
                    continue;
                }
                atomic_min(&nearest[(yy * w + xx) as usize], d);
            }
        }
    });
    let kept: Vec<AtomicU32> = (0..n).map(|_| AtomicU32::new(u32::MAX)).collect();
    let tol = 1.0 + p.tolerance;
    placed.par_iter().for_each(|&(x, y, d, _)| {
        let i = (y * w + x) as usize;
        let front = f32::from_bits(nearest[i].load(Ordering::Relaxed)) as f64;
        if d as f64 <= front * tol {
            atomic_min(&kept[i], d);
        }
    });
    let values: Vec<f32> = kept
        .into_iter()
        .map(|a| {
            let b = a.into_inner();
            if b == u32::MAX {
                0.0
            } else {
                f32::from_bits(b)
            }
        })
        .collect();
    let count = values.iter().filter(|&&z| z > 0.0).count() as u64;
    DepthTarget { values, count }
}

/// A ground-truth depth PNG (16-bit grey, millimetres, 0 = none) as
/// model units, averaged over `downscale × downscale` blocks of valid
/// pixels (a block with fewer than half valid is none).
pub fn read_truth_png(
    path: &Path,
    width: u32,
    height: u32,
    downscale: u32,
    metres_per_unit: f64,
) -> Result<Vec<f32>> {
    let img =
        image::open(path).map_err(|e| Error::bad_file(path, format!("not a depth image: {e}")))?;
    let grey = match img {
        image::DynamicImage::ImageLuma16(g) => g,
        other => {
            return Err(Error::bad_file(
                path,
                format!(
                    "a {:?} image: ground-truth depth is 16-bit grey millimetres",
                    other.color()
                ),
            ))
        }
    };
    let (gw, gh) = grey.dimensions();
    let d = downscale.max(1);
    if gw != width * d || gh < height * d {
        return Err(Error::bad_file(
            path,
            format!(
                "{gw}x{gh}: the panorama is {}x{} (before its crop)",
                width * d,
                height * d
            ),
        ));
    }
    let scale = 1e-3 / metres_per_unit;
    Ok((0..height * width)
        .map(|i| {
            let (x, y) = (i % width, i / width);
            let mut sum = 0.0f64;
            let mut valid = 0u32;
            for yy in y * d..(y + 1) * d {
                for xx in x * d..(x + 1) * d {
                    let v = grey.get_pixel(xx, yy).0[0];
                    if v > 0 {
                        sum += v as f64;
                        valid += 1;
                    }
                }
            }
            if 2 * valid < d * d || valid == 0 {
                0.0
            } else {
                (sum / valid as f64 * scale) as f32
            }
        })
        .collect())
}

/// Ground-truth distances (metres; not finite: none) as the 16-bit
/// millimetre PNG that [`read_truth_png`] reads (0 for none and past 65 m).
pub fn truth_png(
    distances: &[f32],
    width: u32,
    height: u32,
) -> image::ImageBuffer<image::Luma<u16>, Vec<u16>> {
    image::ImageBuffer::from_fn(width, height, |x, y| {
        let d = distances[(y * width + x) as usize] as f64 * 1e3;
        image::Luma([if (1.0..65_535.0).contains(&d) {
            d.round() as u16
        } else {
            0
        }])
    })
}

/// A rendered view's depth against ground truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DepthScore {
    /// Mean |E - z| / z over the pixels compared.
    pub abs_rel: f64,
    /// Root mean square of E - z, model units.
    pub rmse: f64,
    /// Pixels with a truth that the render covers (opacity ≥ 0.5), over
    /// the pixels with a truth.
    pub coverage: f64,
    pub pixels: u64,
}

/// The expected depth `E = D / (1 - T)` of a render (its depth `D` and
/// final transmittance `T`) against `truth` (0: none), over the pixels
/// the render covers at least half.
pub fn score_depth(depth: &[f32], final_t: &[f32], truth: &[f32]) -> DepthScore {
    let (mut abs_rel, mut sq, mut n, mut with_truth) = (0.0f64, 0.0f64, 0u64, 0u64);
    for ((&d, &t), &z) in depth.iter().zip(final_t).zip(truth) {
        // (NaN is no truth either.)
        if z.is_nan() || z <= 0.0 {
            continue;
        }
        with_truth += 1;
        let a = 1.0 - t as f64;
        if a < 0.5 {
            continue;
        }
        let e = d as f64 / a;
        let z = z as f64;
        abs_rel += (e - z).abs() / z;
        sq += (e - z) * (e - z);
        n += 1;
    }
    DepthScore {
        abs_rel: if n > 0 { abs_rel / n as f64 } else { f64::NAN },
        rmse: if n > 0 {
            (sq / n as f64).sqrt()
        } else {
            f64::NAN
        },
        coverage: if with_truth > 0 {
            n as f64 / with_truth as f64
        } else {
            0.0
        },
        pixels: n,
    }
}

/// The mean of view scores, weighted by their pixels (None: no pixel).
pub fn mean_score(scores: &[DepthScore]) -> Option<DepthScore> {
    let n: u64 = scores.iter().map(|s| s.pixels).sum();
    if n == 0 {
        return None;
    }
    let w = |f: fn(&DepthScore) -> f64| -> f64 {
        scores
            .iter()
            .filter(|s| s.pixels > 0)
            .map(|s| f(s) * s.pixels as f64)
            .sum::<f64>()
            / n as f64
    };
    Some(DepthScore {
        abs_rel: w(|s| s.abs_rel),
        rmse: w(|s| s.rmse * s.rmse).sqrt(),
        coverage: scores.iter().map(|s| s.coverage).sum::<f64>() / scores.len() as f64,
        pixels: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn erp(width: u32) -> Camera {
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        Camera::equirect(width / 2, id, [0.0; 3])
    }

    /// A wall of points at z = 2 (x, y in ±1, 5 cm apart) and a second
    /// wall behind it at z = 6, six times as wide.
    fn walls() -> Vec<[f32; 3]> {
        let mut p = Vec::new();
        for i in -20..=20 {
            for j in -20..=20 {
                p.push([i as f32 * 0.05, j as f32 * 0.05, 2.0]);
            }
        }
        for i in -120..=120 {
            for j in -20..=20 {
                p.push([i as f32 * 0.05, j as f32 * 0.05, 6.0]);
            }
        }
        p
    }

    #[test]
    fn a_wall_hides_the_points_behind_it_and_keeps_its_own() {
        let cam = erp(256);
        let t = sparse_depth(&walls(), &cam, 0.05, &SparseDepthParams::default());
        let c = CameraF64::new(&cam);
        // Pixels looking at the near wall read 2 (up to its obliquity),
        // never 6; pixels past its edge see the far wall.
        let mut near = 0;
        let mut far = 0;
        for y in 0..cam.height {
            for x in 0..cam.width {
                let z = t.values[(y * cam.width + x) as usize];
                if z == 0.0 {
                    continue;
                }
                let ray = c.ray([x as f64 + 0.5, y as f64 + 0.5]);
                let (rx, ry) = (ray[0] / ray[2], ray[1] / ray[2]);
                if ray[2] > 0.0 && rx.abs() < 0.45 && ry.abs() < 0.45 {
                    assert!(z < 2.5, "pixel ({x}, {y}) behind the wall reads {z}");
                    near += 1;
                } else if ray[2] > 0.0 && rx.abs() > 0.55 && rx.abs() < 0.95 && ry.abs() < 0.15 {
                    assert!(z > 5.0, "pixel ({x}, {y}) beside the wall reads {z}");
                    far += 1;
                }
            }
        }
        assert!(near > 100 && far > 100, "near {near}, far {far}");
        assert_eq!(
            t.count,
            t.values.iter().filter(|&&z| z > 0.0).count() as u64
        );
    }

    #[test]
    fn without_discs_the_far_wall_leaks_through() {
        // The test above fails without the visibility pass: with no disc
        // a far point lands between near points.
        let cam = erp(1024);
        let p = SparseDepthParams {
            footprint: 0.0,
            tolerance: 0.03,
        };
        let c = CameraF64::new(&cam);
        // Whether a pixel looking at the near wall reads the far one.
        let leaks = |t: &DepthTarget| {
            (0..cam.pixels()).any(|i| {
                let (x, y) = (i as u32 % cam.width, i as u32 / cam.width);
                let ray = c.ray([x as f64 + 0.5, y as f64 + 0.5]);
                let inside = ray[2] > 0.0
                    && (ray[0] / ray[2]).abs() < 0.45
                    && (ray[1] / ray[2]).abs() < 0.45;
                inside && t.values[i] > 5.0
            })
        };
        assert!(leaks(&sparse_depth(&walls(), &cam, 0.05, &p)));
        let kept = sparse_depth(&walls(), &cam, 0.05, &SparseDepthParams::default());
        assert!(!leaks(&kept));
    }

    #[test]
    fn targets_are_the_cameras_depth_and_wrap_the_seam() {
        // One point straight behind the panorama's centre column (the
        // seam, -z) at distance 3, and one in front of a pinhole at z = 4.
        let cam = erp(64);
        let t = sparse_depth(
            &[[0.0, 0.0, -3.0]],
            &cam,
            0.05,
            &SparseDepthParams::default(),
        );
        assert_eq!(t.count, 1);
        let i = t.values.iter().position(|&z| z > 0.0).unwrap() as u32;
        assert!((t.values[i as usize] - 3.0).abs() < 1e-6);
        assert!(i.is_multiple_of(cam.width) || i % cam.width == cam.width - 1);
        let pin = Camera {
            width: 32,
            height: 32,
            fx: 16.0,
            fy: 16.0,
            cx: 16.0,
            cy: 16.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            model: CameraModel::Pinhole,
        };
        let t = sparse_depth(
            &[[1.0, 0.0, 4.0]],
            &pin,
            0.05,
            &SparseDepthParams::default(),
        );
        assert_eq!(t.count, 1);
        assert_eq!(t.values[(16 * 32 + 20) as usize], 4.0);
    }

    #[test]
    fn depth_scores_count_covered_pixels_only() {
        // E = D / (1 - T): 2 / 0.5 = 4 against 5 (rel 0.2); 3 / 1 = 3
        // against 3; an uncovered pixel and one without truth.
        let s = score_depth(
            &[2.0, 3.0, 1.0, 9.0],
            &[0.5, 0.0, 0.9, 0.0],
            &[5.0, 3.0, 2.0, 0.0],
        );
        assert_eq!(s.pixels, 2);
        assert!((s.abs_rel - 0.1).abs() < 1e-12);
        assert!((s.rmse - (0.5f64).sqrt()).abs() < 1e-12);
        assert!((s.coverage - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn truth_pngs_round_trip_in_millimetres() {
        let dir = std::env::temp_dir().join(format!("omnisplat-truth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.png");
        let d = [1.5f32, f32::INFINITY, 2.0, 2.25, 0.0005, 70.0, 3.0, 3.0];
        truth_png(&d, 4, 2).save(&path).unwrap();
        let full = read_truth_png(&path, 4, 2, 1, 0.5).unwrap();
        assert_eq!(full, vec![3.0, 0.0, 4.0, 4.5, 0.0, 0.0, 6.0, 6.0]);
        let half = read_truth_png(&path, 2, 1, 2, 1.0).unwrap();
        // Block 0 has one valid pixel of four (none); block 1 four.
        assert_eq!(half, vec![0.0, 2.5625]);
        assert!(read_truth_png(&path, 8, 2, 1, 1.0).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
