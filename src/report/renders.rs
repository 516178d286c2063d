//! The grid of held-out renders: vanilla | ours(n) | … | ground truth,
//! a few views of the train stage's `<variant>/test/*.png` and
//! `test/gt/*.png`, copied into the report folder so the page embeds only
//! its own files (and stays whole when copied elsewhere).

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;

/// The grid: column titles (variants, then "ground truth") and one row per
/// view; a cell is the image's path relative to the report folder, or None
/// where that variant has no render of the view.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderGrid {
    pub columns: Vec<String>,
    pub rows: Vec<RenderRow>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct RenderRow {
    pub view: String,
    pub cells: Vec<Option<String>>,
}

/// The folder under the report folder that the copies go to.
pub const DIR: &str = "renders";
/// The same for the held-out panoramas (and their face-boundary crops).
pub const PANORAMA_DIR: &str = "renders_erp";

/// A file name that is one plain path component (letters, digits, `-_.`,
/// not starting with a dot): what a run's own names become on disk here.
pub fn safe_name(name: &str) -> String {
    let mut s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() || s.starts_with('.') {
        s.insert(0, '_');
    }
    s
}

/// Vanilla first, then ours(n) by n, then the other variants by name.
fn variant_rank(v: &str) -> (u8, u32, String) {
    if v == crate::stages::fuse::VANILLA {
        (0, 0, String::new())
    } else if let Some(n) = super::tables::ours_n(v) {
        (1, n, String::new())
    } else {
        (2, 0, v.to_string())
    }
}

/// A plain file (not a link) that starts like a PNG.
fn is_png(path: &Path) -> bool {
    let plain = std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_file());
    plain
        && std::fs::read(path)
            .map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n"))
            .unwrap_or(false)
}

fn png_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let e = e.ok()?;
            let name = e.file_name().to_string_lossy().into_owned();
            (name.ends_with(".png") && is_png(&e.path())).then_some(name)
        })
        .collect();
    names.sort();
    names
}

fn subfolders(dir: &Path) -> Vec<(String, PathBuf)> {
    let mut v: Vec<(String, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let e = e.ok()?;
            let path = e.path();
            path.is_dir()
                .then(|| (e.file_name().to_string_lossy().into_owned(), path))
        })
        .collect();
    v.sort();
    v
}

/// The held-out render folders of the run's train stage: `<variant>/test`
/// of the trainings on cube faces (a `<variant>_erp` training's held-out
/// views are panoramas: [`panorama_columns`]).
pub fn train_columns(train_dir: &Path) -> Vec<(String, PathBuf)> {
    subfolders(train_dir)
        .into_iter()
        .filter(|(v, _)| !on_panoramas(v))
        .map(|(v, p)| (v, p.join("test")))
        .filter(|(_, t)| t.is_dir())
        .collect()
}

/// Whether the run's training `variant` trained on the panoramas
/// (`<variant>_erp`, or `<variant>_erp_depth` with LiDAR depth).
fn on_panoramas(variant: &str) -> bool {
    variant.ends_with("_erp") || variant.ends_with("_erp_depth")
}

/// The held-out panoramas of the run's train stage, rendered as ERP by
/// every training: `<variant>/test_erp` of those on the cube faces,
/// `<variant>_erp/test` of those on the panoramas.
pub fn panorama_columns(train_dir: &Path) -> Vec<(String, PathBuf)> {
    subfolders(train_dir)
        .into_iter()
        .map(|(v, p)| {
            if on_panoramas(&v) {
                (format!("{v} (on panoramas)"), p.join("test"))
            } else {
                (format!("{v} (on faces)"), p.join("test_erp"))
            }
        })
        .filter(|(_, t)| t.is_dir())
        .collect()
}

/// The longitude where the F and R cube faces meet, 45°: a seam of a
/// training on faces shows there.
const BOUNDARY_LONGITUDE_DEG: f64 = 45.0;

/// Crops of every cell of `grid` (panoramas) around the F | R face
/// boundary: an eighth of the width centred on longitude 45°, the middle
/// half of the rows (where the boundary is a vertical line), scaled ×3
/// (nearest), written under `report_dir/<sub>/crops/`.
pub fn boundary_crops(grid: &RenderGrid, report_dir: &Path, sub: &str) -> Result<RenderGrid> {
    let crop = |rel: &str| -> Result<String> {
        let from = report_dir.join(rel);
        let img = crate::io::image::load_image(&from)?;
        let (w, h) = (img.width, img.height);
        let centre = ((BOUNDARY_LONGITUDE_DEG / 360.0 + 0.5) * w as f64).round() as i64;
        let half = (w as i64 / 16).max(1);
        let (y0, y1) = (h / 4, (3 * h / 4).max(h / 4 + 1).min(h));
        const SCALE: u32 = 3;
        let cw = 2 * half as u32;
        let ch = y1 - y0;
        let mut pixels = Vec::with_capacity((cw * ch * SCALE * SCALE) as usize);
        for y in 0..ch * SCALE {
            for x in 0..cw * SCALE {
                // Columns wrap (a panorama is periodic across).
                let sx = (centre - half + (x / SCALE) as i64).rem_euclid(w as i64) as u32;
                pixels.push(img.pixels[((y0 + y / SCALE) * w + sx) as usize]);
            }
        }
        let out = crate::io::image::PackedImage::new(cw * SCALE, ch * SCALE, pixels);
        let rel_out = rel.replacen(&format!("{sub}/"), &format!("{sub}/crops/"), 1);
        let to = report_dir.join(&rel_out);
        let parent = to.parent().expect("a file in a folder");
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        crate::io::image::save_png(&to, &out)?;
        Ok(rel_out)
    };
    let rows = grid
        .rows
        .iter()
        .map(|r| {
            Ok(RenderRow {
                view: r.view.clone(),
                cells: r
                    .cells
                    .iter()
                    .map(|c| c.as_deref().map(crop).transpose())
                    .collect::<Result<_>>()?,
            })
        })
        .collect::<Result<_>>()?;
    Ok(RenderGrid {
        columns: grid.columns.clone(),
        rows,
    })
}

/// The held-out render folders of a sweep: `<variant>/seed_<s>/test` of
/// each variant's lowest seed that has renders.
pub fn sweep_columns(sweep_dir: &Path) -> Vec<(String, PathBuf)> {
    subfolders(sweep_dir)
        .into_iter()
        .filter_map(|(v, p)| {
            let mut seeds: Vec<(u64, PathBuf)> = subfolders(&p)
                .into_iter()
                .filter_map(|(name, q)| {
                    let s = name.strip_prefix("seed_")?.parse().ok()?;
                    let test = q.join("test");
                    test.is_dir().then_some((s, test))
                })
                .collect();
            seeds.sort();
            Some((v, seeds.into_iter().next()?.1))
        })
        .collect()
}

/// Copy up to `max_views` views (evenly spread over the held-out ones) of
/// every variant's render folder in `columns` (variant, `.../test`), and
/// their ground truth (`test/gt` of the first), into `report_dir/<sub>/`
/// ([`DIR`] or [`PANORAMA_DIR`]).
pub fn copy_renders(
    mut columns: Vec<(String, PathBuf)>,
    report_dir: &Path,
    max_views: usize,
    sub: &str,
) -> Result<RenderGrid> {
    columns.sort_by_key(|(v, _)| variant_rank(v));
    let Some((_, first)) = columns.first() else {
        return Err(Error::InvalidArgument(
            "no <variant>/test/ folder of held-out renders".into(),
        ));
    };
    let first = first.clone();
    let gt_dir = first.join("gt");
    let all: Vec<String> = png_names(&first)
        .into_iter()
        .filter(|n| is_png(&gt_dir.join(n)))
        .collect();
    if all.is_empty() {
        return Err(Error::bad_file(
            &first,
            "no held-out render with its ground truth in gt/",
        ));
    }
    let take = all.len().min(max_views.max(1));
    let views: Vec<&String> = (0..take).map(|i| &all[i * all.len() / take]).collect();

    let out = report_dir.join(sub);
    // The copies of an earlier report go: the grid is this run's views only.
    if out.is_dir() {
        std::fs::remove_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    }
    let copy = |from: &Path, column: &str, view: &str| -> Result<Option<String>> {
        if !is_png(from) {
            return Ok(None);
        }
        let rel = format!("{sub}/{}/{}", safe_name(column), safe_name(view));
        let to = report_dir.join(&rel);
        let parent = to.parent().expect("a file in a folder");
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        let bytes = std::fs::read(from).map_err(|e| Error::io(from, e))?;
        write_atomic(&to, &bytes)?;
        Ok(Some(rel))
    };
    let mut rows = Vec::new();
    for view in views {
        let mut cells = Vec::new();
        for (v, test) in &columns {
            cells.push(copy(&test.join(view), v, view)?);
        }
        cells.push(copy(&gt_dir.join(view), "ground-truth", view)?);
        rows.push(RenderRow {
            view: view.clone(),
            cells,
        });
    }
    let mut titles: Vec<String> = columns.into_iter().map(|(v, _)| v).collect();
    titles.push("ground truth".to_string());
    Ok(RenderGrid {
        columns: titles,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safe_names_are_one_plain_component() {
        assert_eq!(safe_name("ours_n10"), "ours_n10");
        assert_eq!(safe_name("../../etc/passwd"), "_.._.._etc_passwd");
        assert!(!safe_name("../x").contains('/'));
        assert!(!safe_name("..").starts_with('.'));
        assert_eq!(safe_name(""), "_");
        assert_eq!(safe_name("a<b>.png"), "a_b_.png");
    }

    #[test]
    fn panoramas_of_both_cameras_are_gridded_and_cropped_at_the_face_boundary() {
        use crate::io::image::{load_image, save_png, PackedImage};
        let tmp = tempfile::tempdir().unwrap();
        let train = tmp.path().join("train");
        // A 64 x 32 panorama whose pixel (x, y) encodes x and y.
        let pano = PackedImage::new(
            64,
            32,
            (0..64 * 32).map(|i| (i % 64) | (i / 64) << 8).collect(),
        );
        let face = PackedImage::new(8, 8, vec![7; 64]);
        for (dir, img) in [
            ("ours_n5/test", &face),
            ("ours_n5/test/gt", &face),
            ("ours_n5/test_erp", &pano),
            ("ours_n5/test_erp/gt", &pano),
            ("ours_n5_erp/test", &pano),
            ("ours_n5_erp/test/gt", &pano),
            ("ours_n5_erp_depth/test", &pano),
            ("ours_n5_erp_depth/test/gt", &pano),
        ] {
            std::fs::create_dir_all(train.join(dir)).unwrap();
            let name = if img.width == 64 {
                "000000.png"
            } else {
                "000000_F.png"
            };
            save_png(&train.join(dir).join(name), img).unwrap();
        }
        let faces: Vec<String> = train_columns(&train).into_iter().map(|c| c.0).collect();
        assert_eq!(
            faces,
            ["ours_n5"],
            "a training on panoramas has no face renders"
        );
        let columns = panorama_columns(&train);
        let names: Vec<&str> = columns.iter().map(|c| c.0.as_str()).collect();
        assert_eq!(
            names,
            [
                "ours_n5 (on faces)",
                "ours_n5_erp (on panoramas)",
                "ours_n5_erp_depth (on panoramas)"
            ]
        );
        let report = tmp.path().join("report");
        let grid = copy_renders(columns, &report, 4, PANORAMA_DIR).unwrap();
        assert_eq!(grid.rows.len(), 1);
        assert!(grid.rows[0].cells.iter().all(|c| c.is_some()));
        let crops = boundary_crops(&grid, &report, PANORAMA_DIR).unwrap();
        for cell in crops.rows[0].cells.iter().flatten() {
            assert!(cell.starts_with("renders_erp/crops/"), "{cell}");
            let c = load_image(&report.join(cell)).unwrap();
            // 2 * 64/16 columns and 16 rows, x3.
            assert_eq!((c.width, c.height), (24, 48));
            // Centred on longitude 45°: column 40 of 64, rows from 8.
            assert_eq!(c.pixels[0] & 0xffff, 36 | 8 << 8);
            assert_eq!(c.pixels[(c.width - 1) as usize] & 0xffff, 43 | 8 << 8);
        }
    }

    #[test]
    fn variants_order_vanilla_then_ours_by_n_then_the_rest() {
        let mut v = vec!["no-prism", "ours_n30", "vanilla", "ours_n5"];
        v.sort_by_key(|v| variant_rank(v));
        assert_eq!(v, ["vanilla", "ours_n5", "ours_n30", "no-prism"]);
    }
}
