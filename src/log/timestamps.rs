//! Timestamp tables: `index,timestamp_ns` CSV (a header line is optional;
//! a single `timestamp_ns` column is accepted too; `#` starts a comment
//! line). Times must be integers in nanoseconds and strictly increasing.
//! Read with the `csv` crate, so quoted fields (as spreadsheet tools write
//! them) are read as their values.

use std::path::Path;

use crate::error::{Error, Result};

pub fn read_timestamps(path: &Path) -> Result<Vec<i64>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        // One or two columns: the timestamp is the last field of each row.
        .flexible(true)
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .from_reader(file);
    let mut out = Vec::new();
    let mut first_row = true;
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e
                .position()
                .map_or(String::new(), |p| format!("line {}: ", p.line()));
            Error::bad_file(path, format!("{line}not a timestamp table: {e}"))
        })?;
        let line = record.position().map_or(0, |p| p.line());
        if record.iter().all(str::is_empty) {
            continue;
        }
        let header = std::mem::replace(&mut first_row, false);
        let value = record.iter().next_back().unwrap_or("");
        match value.parse::<i64>() {
            Ok(t) => {
                if let Some(&prev) = out.last() {
                    if t <= prev {
                        return Err(Error::bad_file(
                            path,
                            format!(
                                "line {line}: timestamp {t} ns does not increase (previous {prev} ns)"
                            ),
                        ));
                    }
                }
                out.push(t);
            }
            Err(_) if header => continue,
            Err(_) => {
                return Err(Error::bad_file(
                    path,
                    format!("line {line}: '{value}' is not an integer timestamp in ns"),
                ))
            }
        }
    }
    if out.is_empty() {
        return Err(Error::bad_file(path, "no timestamps"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(text: &str) -> Result<Vec<i64>> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        std::fs::write(&p, text).unwrap();
        read_timestamps(&p)
    }

    #[test]
    fn headers_comments_blank_lines_quotes_and_one_column() {
        let t = read("# written by hand\nindex,timestamp_ns\n0, 100\n\n\"1\",\"300\"\n").unwrap();
        assert_eq!(t, vec![100, 300]);
        assert_eq!(read("5\n7\n").unwrap(), vec![5, 7]);
    }

    #[test]
    fn bad_rows_name_their_line() {
        let e = read("index,timestamp_ns\n0,100\n1,x\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("t.csv") && e.contains("line 3") && e.contains("'x'"),
            "{e}"
        );
        let e = read("0,100\n1,50\n").unwrap_err().to_string();
        assert!(
            e.contains("line 2") && e.contains("does not increase"),
            "{e}"
        );
        let e = read("# nothing\n").unwrap_err().to_string();
        assert!(e.contains("no timestamps"), "{e}");
    }
}
