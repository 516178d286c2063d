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

/// The held-out render folders of the run's train stage: `<variant>/test`.
pub fn train_columns(train_dir: &Path) -> Vec<(String, PathBuf)> {
    subfolders(train_dir)
        .into_iter()
        .map(|(v, p)| (v, p.join("test")))
        .filter(|(_, t)| t.is_dir())
        .collect()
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
/// their ground truth (`test/gt` of the first), into `report_dir/renders/`.
pub fn copy_renders(
    mut columns: Vec<(String, PathBuf)>,
    report_dir: &Path,
    max_views: usize,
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

    let out = report_dir.join(DIR);
    // The copies of an earlier report go: the grid is this run's views only.
    if out.is_dir() {
        std::fs::remove_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    }
    let copy = |from: &Path, column: &str, view: &str| -> Result<Option<String>> {
        if !is_png(from) {
            return Ok(None);
        }
        let rel = format!("{DIR}/{}/{}", safe_name(column), safe_name(view));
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
    fn variants_order_vanilla_then_ours_by_n_then_the_rest() {
        let mut v = vec!["no-prism", "ours_n30", "vanilla", "ours_n5"];
        v.sort_by_key(|v| variant_rank(v));
        assert_eq!(v, ["vanilla", "ours_n5", "ours_n30", "no-prism"]);
    }
}
