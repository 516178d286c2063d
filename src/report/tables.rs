//! The run's CSV tables, read by header name: a column that a later
//! version adds (the sweep's `lpips`, `model_mb`) is picked up, and one that
//! an older run lacks is simply absent, never a misread neighbour.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A CSV table as text: the header and rows as wide as it.
#[derive(Debug, Clone)]
pub struct Table {
    pub path: PathBuf,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    pub fn read(path: &Path) -> Result<Table> {
        let bad =
            |e: &dyn std::fmt::Display| Error::bad_file(path, format!("not a CSV table: {e}"));
        let mut reader = csv::Reader::from_path(path).map_err(|e| match e.kind() {
            csv::ErrorKind::Io(io) if io.kind() == std::io::ErrorKind::NotFound => {
                Error::bad_file(path, "no such file")
            }
            _ => bad(&e),
        })?;
        let header = reader
            .headers()
            .map_err(|e| bad(&e))?
            .iter()
            .map(str::to_string)
            .collect();
        let rows = reader
            .records()
            .map(|r| {
                r.map(|r| r.iter().map(str::to_string).collect())
                    .map_err(|e| bad(&e))
            })
            .collect::<Result<Vec<Vec<String>>>>()?;
        Ok(Table {
            path: path.to_path_buf(),
            header,
            rows,
        })
    }

    pub fn column(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// Row `row`'s field in column `name` (None when the table has no such column).
    pub fn field<'a>(&self, row: &'a [String], name: &str) -> Option<&'a str> {
        row.get(self.column(name)?).map(String::as_str)
    }

    /// The field as a finite number (None when absent, blank, "-" or not a number).
    pub fn number(&self, row: &[String], name: &str) -> Option<f64> {
        self.field(row, name)?
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
    }

    /// The column `name` is there and at least one row has a number in it.
    pub fn has_numbers(&self, name: &str) -> bool {
        self.rows.iter().any(|r| self.number(r, name).is_some())
    }
}

/// `n` of a variant named `ours_n<N>` (the fuse stage's naming).
pub fn ours_n(variant: &str) -> Option<u32> {
    variant.strip_prefix("ours_n")?.parse().ok()
}

/// One trained model: a row of `train/results.csv` or `sweep/sweep.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultRow {
    pub variant: String,
    /// The `n` column, else the n in the variant's name; None for the references.
    pub n: Option<u32>,
    /// Every numeric field, by column name.
    pub values: BTreeMap<String, f64>,
}

/// The rows of a results table; it must have a `variant` column.
pub fn result_rows(table: &Table) -> Result<Vec<ResultRow>> {
    if table.column("variant").is_none() {
        return Err(Error::bad_file(
            &table.path,
            "no variant column: not a training results table",
        ));
    }
    Ok(table
        .rows
        .iter()
        .map(|r| {
            let variant = table.field(r, "variant").unwrap_or_default().to_string();
            // The charts against n are the cube faces' (the seed paper's
            // comparison): a training on the panoramas scores other
            // held-out views, so it stays out of them (its row is still
            // in the tables).
            let on_panoramas = table.field(r, "camera") == Some("erp");
            let n = table
                .number(r, "n")
                .filter(|n| *n >= 0.0 && n.fract() == 0.0)
                .map(|n| n as u32)
                .or_else(|| ours_n(&variant))
                .filter(|_| !on_panoramas);
            let values = table
                .header
                .iter()
                .filter(|h| *h != "variant")
                .filter_map(|h| Some((h.clone(), table.number(r, h)?)))
                .collect();
            ResultRow { variant, n, values }
        })
        .collect())
}

/// The first of `names` that some row has a number for (a metric that
/// goes by two names, e.g. `lpips` in the sweep and `test_lpips` in train).
pub fn metric_name<'a>(rows: &[ResultRow], names: &[&'a str]) -> Option<&'a str> {
    names
        .iter()
        .copied()
        .find(|m| rows.iter().any(|r| r.values.contains_key(*m)))
}

/// Mean of `metric` per n over the `ours` rows (several seeds of one n
/// are averaged), sorted by n.
pub fn mean_by_n(rows: &[ResultRow], metric: &str) -> Vec<(u32, f64)> {
    let mut by_n: BTreeMap<u32, (f64, usize)> = BTreeMap::new();
    for r in rows {
        if let (Some(n), Some(v)) = (r.n, r.values.get(metric)) {
            let e = by_n.entry(n).or_insert((0.0, 0));
            e.0 += v;
            e.1 += 1;
        }
    }
    by_n.into_iter()
        .map(|(n, (s, c))| (n, s / c as f64))
        .collect()
}

/// Mean of `metric` over the rows of one reference variant (`vanilla`, `no-prism`).
pub fn reference_mean(rows: &[ResultRow], variant: &str, metric: &str) -> Option<f64> {
    let v: Vec<f64> = rows
        .iter()
        .filter(|r| r.variant == variant)
        .filter_map(|r| r.values.get(metric).copied())
        .collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> Table {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        std::fs::write(&p, text).unwrap();
        Table::read(&p).unwrap()
    }

    #[test]
    fn columns_are_read_by_name_whatever_their_order() {
        let t = table("test_psnr,variant,n,seed,lpips\n20.5,ours_n5,5,0,0.31\n19.0,vanilla,,0,-\n21.5,ours_n5,5,1,0.29\n");
        let rows = result_rows(&t).unwrap();
        assert_eq!(rows[0].n, Some(5));
        assert_eq!(rows[1].n, None);
        assert_eq!(rows[1].values.get("lpips"), None, "a '-' is no number");
        assert_eq!(mean_by_n(&rows, "test_psnr"), vec![(5, 21.0)]);
        assert_eq!(reference_mean(&rows, "vanilla", "test_psnr"), Some(19.0));
        assert_eq!(metric_name(&rows, &["test_lpips", "lpips"]), Some("lpips"));
    }

    #[test]
    fn n_comes_from_the_variant_name_without_an_n_column() {
        let t = table("variant,camera,test_psnr\nours_n30_erp,erp,3\nours_n30,pinhole,4\n");
        let rows = result_rows(&t).unwrap();
        assert_eq!(
            rows[0].n, None,
            "a training on the panoramas is not charted against n"
        );
        assert_eq!(rows[1].n, Some(30));
        assert_eq!(mean_by_n(&rows, "test_psnr"), vec![(30, 4.0)]);
        let t = table("variant,test_psnr\nours_n30,1\nno-prism,2\n");
        let rows = result_rows(&t).unwrap();
        assert_eq!((rows[0].n, rows[1].n), (Some(30), None));
    }

    #[test]
    fn a_table_without_variants_is_refused_with_its_path() {
        let t = table("a,b\n1,2\n");
        let e = result_rows(&t).unwrap_err().to_string();
        assert!(e.contains("t.csv") && e.contains("variant"), "{e}");
    }
}
