//! The overlay check the seed paper recommends before training: the
//! coloured LiDAR map projected into one keyframe's ERP frame. When the
//! extrinsic, the poses and the time bases agree, the points' colours sit
//! on the pixels they came from and edges in depth line up with edges in
//! the image; when they do not, the figure shows it at a glance.
//!
//! The frame's pose is the chain colorize uses
//! ([`crate::stages::colorize::cam_from_world`]), the pixel the ERP
//! convention's ([`crate::geometry::erp::pixel_from_ray`]), and which points
//! the frame sees is decided by colorize's own occlusion test, run on this
//! one frame; so the figure shows what colorize did, not a second opinion.
//!
//! The figure stacks three panels: the frame; the points in their map
//! colour over the frame in grey; the points coloured by range over it. The
//! check also gives a number: the mean colour difference between a point
//! and the pixel under it, beside the same with the frame turned a quarter
//! turn, what a frame registered that badly would give.

use std::path::Path;

use glam::DVec3;
use image::{Rgb, RgbImage};

use crate::artifacts::digest_file;
use crate::error::{Error, Result};
use crate::geometry::erp::pixel_from_ray;
use crate::gpu::Compute;
use crate::io::atomic::write_atomic;
use crate::io::image::{load_image, unpack, PackedImage};
use crate::io::pointcloud::read_scan;
use crate::kernels::colorize::{colorize, ColorizeOptions, View, UNSEEN_FRAME};
use crate::stages::colorize::cam_from_world;
use crate::stages::lidar_map::read_trajectory;

use super::collect::RunInfo;

/// Width of the figure's panels at most (the frame is scaled down to it).
pub const MAX_WIDTH: u32 = 1024;
/// Points drawn at most (a regular subsample of the visible ones).
pub const MAX_DRAWN: usize = 40_000;

/// What the overlay check found.
#[derive(Debug, Clone, PartialEq)]
pub struct OverlayCheck {
    /// The keyframe's frame index and image file name.
    pub frame: u32,
    pub frame_file: String,
    pub map_points: usize,
    /// Map points the frame sees (colorize's occlusion test).
    pub visible_points: usize,
    pub drawn_points: usize,
    /// Mean |point colour − pixel under it| over the visible points, in
    /// 8-bit levels (the mean of the three channels).
    pub colour_difference: f64,
    /// The same with the frame turned 90° in longitude.
    pub colour_difference_turned: f64,
    /// Size of the figure (all three panels).
    pub width: u32,
    pub height: u32,
}

/// A visible map point where the frame sees it.
#[derive(Debug, Clone, Copy)]
struct Projected {
    u: f64,
    v: f64,
    range: f64,
    rgb: [u8; 3],
}

/// The frame file must be the one the run ingested: `ingest/stage.json`
/// holds its digest. A frame changed since would draw a misleading check.
fn check_unchanged(info: &RunInfo, frame: &Path) -> Result<()> {
    let Some(record) = info.done("ingest") else {
        return Ok(());
    };
    let Ok(canonical) = std::fs::canonicalize(frame) else {
        return Err(Error::bad_file(frame, "the run's frame is no longer there"));
    };
    let canonical = canonical.to_string_lossy();
    if let Some(recorded) = record.inputs.iter().find(|d| d.path == canonical) {
        let now = digest_file(frame)?;
        if now.sha256 != recorded.sha256 {
            return Err(Error::bad_file(
                frame,
                "changed since the run ingested it: the overlay would not show the run's frame",
            ));
        }
    }
    Ok(())
}

/// The colorize options the run used (its `stage.json` parameters), so the
/// occlusion test is the one that coloured the map.
fn colorize_options(info: &RunInfo) -> ColorizeOptions {
    info.done("colorize")
        .and_then(|r| serde_json::from_value(r.parameters.clone()).ok())
        .unwrap_or_default()
}

/// Colour of a range on a blue (far) to red (near) ramp; `t` in [0, 1], 0 near.
fn range_colour(t: f64) -> [u8; 3] {
    const STOPS: [(f64, [f64; 3]); 5] = [
        (0.0, [220.0, 20.0, 20.0]),
        (0.25, [255.0, 200.0, 0.0]),
        (0.5, [30.0, 200.0, 80.0]),
        (0.75, [0.0, 170.0, 255.0]),
        (1.0, [40.0, 40.0, 190.0]),
    ];
    let t = t.clamp(0.0, 1.0);
    let k = STOPS.iter().position(|s| s.0 >= t).unwrap_or(4).max(1);
    let (a, b) = (STOPS[k - 1], STOPS[k]);
    let s = (t - a.0) / (b.0 - a.0);
    std::array::from_fn(|c| (a.1[c] + s * (b.1[c] - a.1[c])).round() as u8)
}

fn pixel(image: &PackedImage, u: f64, v: f64) -> [u8; 3] {
    let (w, h) = (image.width as i64, image.height as i64);
    let x = (u.round() as i64).rem_euclid(w);
    let y = (v.round() as i64).clamp(0, h - 1);
    let p = unpack(image.pixels[(y * w + x) as usize]);
    [p[0], p[1], p[2]]
}

fn difference(a: [u8; 3], b: [u8; 3]) -> f64 {
    (0..3)
        .map(|c| (a[c] as f64 - b[c] as f64).abs())
        .sum::<f64>()
        / 3.0
}

/// Draw the overlay of the middle keyframe into `out` (PNG) and measure it.
pub fn overlay(compute: &Compute, info: &RunInfo, out: &Path) -> Result<OverlayCheck> {
    let run = &info.dir;
    let ingested = crate::stages::ingest::load(&run.join("ingest"))?;
    let keyframes_dir = run.join("keyframes");
    let keyframes = crate::stages::keyframes::load(&keyframes_dir)?;
    let &k = keyframes.get(keyframes.len() / 2).ok_or_else(|| {
        Error::bad_file(keyframes_dir.join("keyframes.json"), "no keyframe listed")
    })?;
    let frame = ingested
        .log
        .frames
        .iter()
        .find(|f| f.index == k)
        .ok_or_else(|| {
            Error::bad_file(
                run.join("ingest").join("log.json"),
                format!("keyframe {k} is not a frame of the ingested log"),
            )
        })?;
    check_unchanged(info, &frame.path)?;
    let image = load_image(&frame.path)?;
    let (w, h) = (image.width, image.height);
    if w == 0 || w != 2 * h {
        return Err(Error::bad_file(
            &frame.path,
            format!("not a 2:1 ERP frame ({w}x{h})"),
        ));
    }
    let trajectory = read_trajectory(&run.join("lidar-map").join("trajectory.json"))?;
    let map_path = run.join("colorize").join("coloured_map.ply");
    let map = read_scan(&map_path)?.cloud;
    let rgb = map
        .rgb
        .as_ref()
        .ok_or_else(|| Error::bad_file(&map_path, "no red/green/blue: not a coloured map"))?;
    let lidar_from_cam = ingested.log.t_cam_lidar.inverse();
    let cam_from_world = cam_from_world(&trajectory, &lidar_from_cam, frame.timestamp_ns);
    let options = colorize_options(info);
    let seen = colorize(
        compute,
        &map.points,
        std::iter::once(Ok(View {
            image: image.clone(),
            cam_from_world,
        })),
        &options,
    )?;
    let visible: Vec<Projected> = (0..map.len())
        .filter(|&i| seen.frame[i] != UNSEEN_FRAME)
        .map(|i| {
            let p = map.points[i];
            let c =
                cam_from_world.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            let (u, v) = pixel_from_ray(c, w, h);
            Projected {
                u,
                v,
                range: c.length(),
                rgb: rgb[i],
            }
        })
        .collect();
    let mean = |turn: f64| {
        if visible.is_empty() {
            return f64::NAN;
        }
        visible
            .iter()
            .map(|p| difference(p.rgb, pixel(&image, p.u + turn, p.v)))
            .sum::<f64>()
            / visible.len() as f64
    };
    let colour_difference = mean(0.0);
    let colour_difference_turned = mean(w as f64 / 4.0);

    let (figure, drawn) = draw(&image, &visible);
    let (width, height) = figure.dimensions();
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(figure)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::bad_file(out, format!("cannot encode PNG: {e}")))?;
    write_atomic(out, &png)?;
    Ok(OverlayCheck {
        frame: k,
        frame_file: frame
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        map_points: map.len(),
        visible_points: visible.len(),
        drawn_points: drawn,
        colour_difference,
        colour_difference_turned,
        width,
        height,
    })
}

/// The three panels, stacked; returns the figure and the points drawn.
fn draw(image: &PackedImage, visible: &[Projected]) -> (RgbImage, usize) {
    let w = image.width;
    let scale = (MAX_WIDTH as f64 / w as f64).min(1.0);
    let fw = ((w as f64 * scale).round() as u32).max(2);
    let fh = (fw / 2).max(1);
    let frame = image::imageops::resize(
        &image.to_rgba(),
        fw,
        fh,
        image::imageops::FilterType::Triangle,
    );
    let mut figure = RgbImage::new(fw, 3 * fh);
    for (x, y, p) in frame.enumerate_pixels() {
        figure.put_pixel(x, y, Rgb([p[0], p[1], p[2]]));
        // Grey and dimmed under the points, so that their colours show:
        // where the map's colours rebuild the frame above, they match it.
        let luma = (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64) * 0.6 + 30.0;
        let g = luma.round().min(255.0) as u8;
        figure.put_pixel(x, y + fh, Rgb([g, g, g]));
        figure.put_pixel(x, y + 2 * fh, Rgb([g, g, g]));
    }
    // A regular subsample, drawn far to near so near points stay on top.
    let stride = visible.len().div_ceil(MAX_DRAWN).max(1);
    let mut drawn: Vec<&Projected> = visible.iter().step_by(stride).collect();
    drawn.sort_by(|a, b| b.range.total_cmp(&a.range));
    // Ranges on a log scale between the 2nd and 98th percentile.
    let mut logs: Vec<f64> = drawn.iter().map(|p| p.range.max(1e-3).ln()).collect();
    logs.sort_by(f64::total_cmp);
    let (lo, hi) = match (logs.first(), logs.last()) {
        (Some(_), Some(_)) => (
            logs[logs.len() * 2 / 100],
            logs[(logs.len() * 98 / 100).min(logs.len() - 1)],
        ),
        _ => (0.0, 1.0),
    };
    let radius: i64 = if fw >= 512 { 1 } else { 0 };
    for p in &drawn {
        let x = ((p.u + 0.5) * scale - 0.5).round() as i64;
        let y = ((p.v + 0.5) * scale - 0.5).round() as i64;
        let t = if hi > lo {
            (p.range.max(1e-3).ln() - lo) / (hi - lo)
        } else {
            0.5
        };
        let by_range = range_colour(t);
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                let xx = (x + dx).rem_euclid(fw as i64) as u32;
                let yy = y + dy;
                if yy < 0 || yy >= fh as i64 {
                    continue;
                }
                figure.put_pixel(xx, yy as u32 + fh, Rgb(p.rgb));
                figure.put_pixel(xx, yy as u32 + 2 * fh, Rgb(by_range));
            }
        }
    }
    (figure, drawn.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_range_ramp_runs_from_red_to_blue_through_its_stops() {
        assert_eq!(range_colour(0.0), [220, 20, 20]);
        assert_eq!(range_colour(0.5), [30, 200, 80]);
        assert_eq!(range_colour(1.0), [40, 40, 190]);
        assert_eq!(range_colour(-3.0), range_colour(0.0));
        let mid = range_colour(0.125);
        assert!(mid[0] > 220 && mid[1] > 20 && mid[1] < 200, "{mid:?}");
    }

    #[test]
    fn pixels_wrap_in_longitude_and_clamp_in_latitude() {
        let img = PackedImage::from_fn(8, 4, |x, y| [x as u8, y as u8, 0, 255]);
        assert_eq!(pixel(&img, 8.2, 1.0), [0, 1, 0]);
        assert_eq!(pixel(&img, -1.0, 9.0), [7, 3, 0]);
    }
}
