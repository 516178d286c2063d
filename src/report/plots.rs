//! The report's charts, drawn with plotters into SVG. The SVG backend
//! writes text as `<text>` elements that the browser lays out with its own
//! fonts, so drawing needs no font file and no system font library (the CI
//! machine has neither fontconfig nor freetype to count on), and every
//! label is escaped by the backend.
//!
//! Each function takes plain numbers (what [`super`] read from the run)
//! and writes one figure atomically; none reads a file.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;

type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;
type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// Size of a single chart, pixels.
pub const SIZE: (u32, u32) = (720, 480);

const LIDAR: RGBColor = RGBColor(31, 119, 180);
const SFM: RGBColor = RGBColor(214, 39, 40);
const TRUTH: RGBColor = RGBColor(60, 60, 60);
const OURS: RGBColor = RGBColor(44, 160, 44);
const VANILLA: RGBColor = RGBColor(255, 127, 14);
const NO_PRISM: RGBColor = RGBColor(148, 103, 189);
const GRID: RGBColor = RGBColor(232, 232, 232);

const FONT: &str = "sans-serif";

/// Draw into an SVG of `size` and write it to `path` (atomically).
fn render(path: &Path, size: (u32, u32), draw: impl FnOnce(&Area) -> DrawResult) -> Result<()> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        let drawn = (|| -> DrawResult {
            root.fill(&WHITE)?;
            draw(&root)?;
            root.present()?;
            Ok(())
        })();
        drawn.map_err(|e| Error::Stage(format!("{}: cannot draw: {e}", path.display())))?;
    }
    write_atomic(path, svg.as_bytes())
}

/// `lo..hi` widened by `pad` of its span each side (a unit span when empty).
fn padded(lo: f64, hi: f64, pad: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= 1e-12 {
        let d = if lo.abs() > 1e-9 { lo.abs() * 0.1 } else { 1.0 };
        return (lo - d, hi + d);
    }
    (lo - pad * span, hi + pad * span)
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    })
}

/// One named trajectory of the top-down plot, (x, y) in metres.
pub struct Track<'a> {
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
}

/// The top-down view (world x right, y up) of the LiDAR trajectory, the
/// SfM keyframe centres placed in the world, and the ground truth, at equal
/// scale on both axes so the shapes compare.
pub fn trajectories(
    path: &Path,
    lidar: Track,
    sfm: Option<Track>,
    truth: Option<Track>,
) -> Result<()> {
    let all = || {
        lidar
            .points
            .iter()
            .chain(sfm.iter().flat_map(|t| t.points))
            .chain(truth.iter().flat_map(|t| t.points))
    };
    let (x0, x1) = padded(
        bounds(all().map(|p| p.0)).0,
        bounds(all().map(|p| p.0)).1,
        0.05,
    );
    let (y0, y1) = padded(
        bounds(all().map(|p| p.1)).0,
        bounds(all().map(|p| p.1)).1,
        0.05,
    );
    // Equal metres per pixel: widen the narrower axis to the plot's aspect
    // (the plotting area is the figure less the label areas and margins).
    let (pw, ph) = (SIZE.0 as f64 - 90.0, SIZE.1 as f64 - 100.0);
    let scale = ((x1 - x0) / pw).max((y1 - y0) / ph);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (x0, x1) = (cx - scale * pw / 2.0, cx + scale * pw / 2.0);
    let (y0, y1) = (cy - scale * ph / 2.0, cy + scale * ph / 2.0);
    render(path, SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Trajectories, top-down (world frame)", (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(54)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .light_line_style(GRID)
            .x_desc("x (m)")
            .y_desc("y (m)")
            .draw()?;
        if let Some(t) = &truth {
            chart
                .draw_series(LineSeries::new(
                    t.points.iter().copied(),
                    TRUTH.stroke_width(1),
                ))?
                .label(t.label)
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], TRUTH));
        }
        chart
            .draw_series(LineSeries::new(
                lidar.points.iter().copied(),
                LIDAR.stroke_width(2),
            ))?
            .label(lidar.label)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], LIDAR.stroke_width(2)));
        if let Some(first) = lidar.points.first() {
            chart.draw_series(std::iter::once(Circle::new(*first, 5, LIDAR.filled())))?;
        }
        if let Some(t) = &sfm {
            chart
                .draw_series(
                    t.points
                        .iter()
                        .map(|p| Cross::new(*p, 4, SFM.stroke_width(2))),
                )?
                .label(t.label)
                .legend(|(x, y)| Cross::new((x + 9, y), 4, SFM.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()?;
        Ok(())
    })
}

/// How one cube face of one keyframe fared in SfM.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaceCell {
    Registered,
    /// Enough keypoints, but not registered.
    Textured,
    /// Too few keypoints to register (sky, a blank wall).
    Untextured,
}

impl FaceCell {
    fn colour(self) -> RGBColor {
        match self {
            FaceCell::Registered => RGBColor(44, 160, 44),
            FaceCell::Textured => RGBColor(255, 127, 14),
            FaceCell::Untextured => RGBColor(200, 200, 200),
        }
    }

    fn label(self) -> &'static str {
        match self {
            FaceCell::Registered => "registered",
            FaceCell::Textured => "textured, not registered",
            FaceCell::Untextured => "too few keypoints",
        }
    }
}

/// The per-keyframe registered faces: a keyframe × face grid (faces in the
/// file order F R B L U D), the legend in the band above the grid.
pub fn faces(path: &Path, cells: &[[FaceCell; 6]]) -> Result<()> {
    const LETTERS: [&str; 6] = ["F", "R", "B", "L", "U", "D"];
    let n = cells.len().max(1);
    render(path, SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("SfM: registered cube faces per keyframe", (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(40)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), -0.5..7.5)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("keyframe")
            .y_desc("face")
            .x_labels(n.min(20))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_labels(8)
            .y_label_formatter(&|y: &f64| {
                let k = y.round();
                if (y - k).abs() < 1e-6 && (0.0..6.0).contains(&k) {
                    LETTERS[k as usize].to_string()
                } else {
                    String::new()
                }
            })
            .draw()?;
        chart.draw_series(cells.iter().enumerate().flat_map(|(k, row)| {
            row.iter().enumerate().map(move |(f, c)| {
                let (x, y) = (k as f64, f as f64);
                Rectangle::new(
                    [(x - 0.45, y - 0.45), (x + 0.45, y + 0.45)],
                    c.colour().filled(),
                )
            })
        }))?;
        for cell in [
            FaceCell::Registered,
            FaceCell::Textured,
            FaceCell::Untextured,
        ] {
            chart
                .draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())?
                .label(cell.label())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], cell.colour().filled())
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()?;
        Ok(())
    })
}

/// One n of the PRISM sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrismPoint {
    pub n: u32,
    pub kept: u64,
    pub reduction_ratio: f64,
}

/// PRISM: points kept (with the raw count as a reference) and the
/// reduction ratio, both against n.
pub fn prism(path: &Path, raw_points: u64, points: &[PrismPoint]) -> Result<()> {
    let (n0, n1) = padded(
        bounds(points.iter().map(|p| p.n as f64)).0,
        bounds(points.iter().map(|p| p.n as f64)).1,
        0.05,
    );
    let kept_max = points
        .iter()
        .map(|p| p.kept)
        .max()
        .unwrap_or(0)
        .max(raw_points) as f64
        * 1.08;
    render(path, (SIZE.0 * 2, SIZE.1), |root| {
        let areas = root.split_evenly((1, 2));
        let (left, right) = (&areas[0], &areas[1]);
        let mut chart = ChartBuilder::on(left)
            .caption("PRISM: points kept vs n", (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(72)
            .build_cartesian_2d(n0..n1, 0.0..kept_max.max(1.0))?;
        chart
            .configure_mesh()
            .light_line_style(GRID)
            .x_desc("n (points per colour bin)")
            .y_desc("points")
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                [(n0, raw_points as f64), (n1, raw_points as f64)],
                TRUTH.stroke_width(1),
            ))?
            .label(format!("coloured map ({raw_points} points)"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], TRUTH));
        let kept: Vec<(f64, f64)> = points.iter().map(|p| (p.n as f64, p.kept as f64)).collect();
        chart
            .draw_series(LineSeries::new(kept.iter().copied(), OURS.stroke_width(2)))?
            .label("kept by PRISM")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], OURS.stroke_width(2)));
        chart.draw_series(kept.iter().map(|p| Circle::new(*p, 4, OURS.filled())))?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()?;

        let mut chart = ChartBuilder::on(right)
            .caption("PRISM: reduction ratio vs n", (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(54)
            .build_cartesian_2d(n0..n1, 0.0..1.0)?;
        chart
            .configure_mesh()
            .light_line_style(GRID)
            .x_desc("n (points per colour bin)")
            .y_desc("1 - kept / raw")
            .draw()?;
        let ratio: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (p.n as f64, p.reduction_ratio))
            .collect();
        chart.draw_series(LineSeries::new(
            ratio.iter().copied(),
            LIDAR.stroke_width(2),
        ))?;
        chart.draw_series(ratio.iter().map(|p| Circle::new(*p, 4, LIDAR.filled())))?;
        Ok(())
    })
}

/// One step of the alignment (similarity, global, icp): None where it failed.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignStep {
    pub name: String,
    pub fitness: Option<f64>,
    pub inlier_rmse_m: Option<f64>,
}

/// Fitness and inlier RMSE per alignment step, as bars, with the gate's
/// thresholds (least fitness, largest RMSE) as lines when known.
pub fn alignment(path: &Path, steps: &[AlignStep], gate: Option<(f64, f64)>) -> Result<()> {
    let names: Vec<String> = steps.iter().map(|s| s.name.clone()).collect();
    let k = steps.len().max(1) as f64;
    let rmse_max = steps
        .iter()
        .filter_map(|s| s.inlier_rmse_m)
        .chain(gate.map(|g| g.1))
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.2;
    let panel = |area: &Area,
                 title: &str,
                 y_desc: &str,
                 y_max: f64,
                 value: &dyn Fn(&AlignStep) -> Option<f64>,
                 threshold: Option<(f64, &str)>,
                 colour: RGBColor|
     -> DrawResult {
        let mut chart = ChartBuilder::on(area)
            .caption(title, (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.5..(k - 0.5), 0.0..y_max)?;
        chart
            .configure_mesh()
            .light_line_style(GRID)
            .disable_x_mesh()
            .x_labels(steps.len().max(1))
            .x_label_formatter(&|x: &f64| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_desc)
            .draw()?;
        chart.draw_series(steps.iter().enumerate().filter_map(|(i, s)| {
            let v = value(s)?;
            let x = i as f64;
            Some(Rectangle::new(
                [(x - 0.3, 0.0), (x + 0.3, v)],
                colour.filled(),
            ))
        }))?;
        chart.draw_series(
            steps
                .iter()
                .enumerate()
                .filter(|(_, s)| value(s).is_none())
                .map(|(i, _)| {
                    Text::new(
                        "failed",
                        (i as f64 - 0.15, y_max * 0.05),
                        (FONT, 14).into_font().color(&SFM),
                    )
                }),
        )?;
        if let Some((t, label)) = threshold {
            chart
                .draw_series(LineSeries::new(
                    [(-0.5, t), (k - 0.5, t)],
                    SFM.stroke_width(2),
                ))?
                .label(label.to_string())
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], SFM.stroke_width(2)));
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font((FONT, 13))
                .draw()?;
        }
        Ok(())
    };
    render(path, (SIZE.0 * 2, SIZE.1), |root| {
        let areas = root.split_evenly((1, 2));
        let (left, right) = (&areas[0], &areas[1]);
        panel(
            left,
            "Alignment: fitness per step",
            "fitness",
            1.0,
            &|s| s.fitness,
            gate.map(|g| (g.0, "gate: least fitness")),
            LIDAR,
        )?;
        panel(
            right,
            "Alignment: inlier RMSE per step",
            "inlier RMSE (m)",
            rmse_max,
            &|s| s.inlier_rmse_m,
            gate.map(|g| (g.1, "gate: largest RMSE")),
            OURS,
        )
    })
}

/// A metric against PRISM's n: ours(n) (mean over seeds) as a line with
/// markers, the references (vanilla, no-prism) as horizontal lines.
pub struct MetricPlot<'a> {
    pub title: &'a str,
    pub y_desc: &'a str,
    /// (n, value), sorted by n.
    pub ours: &'a [(u32, f64)],
    /// The individual runs behind the means (seeds), (n, value).
    pub runs: &'a [(u32, f64)],
    pub vanilla: Option<f64>,
    pub no_prism: Option<f64>,
}

pub fn metric_vs_n(path: &Path, p: &MetricPlot) -> Result<()> {
    let ns = p.ours.iter().chain(p.runs).map(|v| v.0 as f64);
    let (n0, n1) = bounds(ns);
    let (n0, n1) = if n0.is_finite() {
        padded(n0, n1, 0.08)
    } else {
        (0.0, 1.0)
    };
    let values = p
        .ours
        .iter()
        .chain(p.runs)
        .map(|v| v.1)
        .chain(p.vanilla)
        .chain(p.no_prism);
    let (v0, v1) = bounds(values);
    let (v0, v1) = padded(v0, v1, 0.15);
    render(path, SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(p.title, (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(n0..n1, v0..v1)?;
        chart
            .configure_mesh()
            .light_line_style(GRID)
            .x_desc("PRISM n (points per colour bin)")
            .y_desc(p.y_desc)
            .draw()?;
        for (value, label, colour) in [
            (p.vanilla, "vanilla (SfM points only)", VANILLA),
            (p.no_prism, "no-prism (all LiDAR points)", NO_PRISM),
        ] {
            if let Some(v) = value {
                chart
                    .draw_series(LineSeries::new([(n0, v), (n1, v)], colour.stroke_width(2)))?
                    .label(format!("{label}: {}", short(v)))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                    });
            }
        }
        if p.runs.len() > p.ours.len() {
            chart.draw_series(
                p.runs
                    .iter()
                    .map(|r| Circle::new((r.0 as f64, r.1), 2, OURS.mix(0.5).filled())),
            )?;
        }
        if !p.ours.is_empty() {
            let line: Vec<(f64, f64)> = p.ours.iter().map(|v| (v.0 as f64, v.1)).collect();
            chart
                .draw_series(LineSeries::new(line.iter().copied(), OURS.stroke_width(2)))?
                .label("ours(n)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], OURS.stroke_width(2)));
            chart.draw_series(line.iter().map(|v| Circle::new(*v, 4, OURS.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()?;
        Ok(())
    })
}

/// A value with four significant digits, for legends.
fn short(v: f64) -> String {
    if v != 0.0 && v.abs() < 0.01 {
        format!("{v:.2e}")
    } else if v.abs() >= 1000.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.4}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padded_ranges_are_never_empty() {
        assert_eq!(padded(2.0, 2.0, 0.1), (1.8, 2.2));
        assert_eq!(padded(0.0, 0.0, 0.1), (-1.0, 1.0));
        assert_eq!(padded(f64::INFINITY, f64::NEG_INFINITY, 0.1), (0.0, 1.0));
        let (a, b) = padded(0.0, 10.0, 0.1);
        assert!((a + 1.0).abs() < 1e-12 && (b - 11.0).abs() < 1e-12);
    }

    #[test]
    fn a_metric_plot_draws_its_series_and_reference_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.svg");
        metric_vs_n(
            &path,
            &MetricPlot {
                title: "PSNR <held-out>",
                y_desc: "dB",
                ours: &[(5, 20.0), (10, 21.0)],
                runs: &[(5, 20.0), (10, 21.0)],
                vanilla: Some(19.5),
                no_prism: None,
            },
        )
        .unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..40]);
        // The title is escaped by the backend, and both series are there.
        assert!(svg.contains("PSNR &lt;held-out&gt;") && !svg.contains("<held-out>"));
        assert!(svg.contains("vanilla (SfM points only): 19.5"));
        assert!(svg.contains("ours(n)"));
        assert!(svg.matches("<polyline").count() >= 2, "{svg}");
    }
}
