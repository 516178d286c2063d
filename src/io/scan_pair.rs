//! A registration pair on disk, as `../shared/data/real-lidar-pair` and
//! small_gicp's `data/` lay it out: `source.ply`, `target.ply` and
//! `T_target_source.txt` (the 4×4 row-major rigid transform taking source
//! points into the target's frame, metres).

use std::path::Path;

use glam::DVec3;

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::io::pointcloud::read_scan;

/// The two clouds (non-finite points dropped) and the ground truth.
pub struct ScanPair {
    pub source: Vec<DVec3>,
    pub target: Vec<DVec3>,
    pub target_from_source: Se3,
}

/// A 4×4 row-major rigid transform from text: 16 numbers (or the top 12).
pub fn read_matrix(path: &Path) -> Result<Se3> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let v = text
        .split_whitespace()
        .map(|x| x.parse::<f64>())
        .collect::<std::result::Result<Vec<f64>, _>>()
        .map_err(|e| Error::bad_file(path, format!("not a 4x4 matrix of numbers: {e}")))?;
    if v.len() != 16 && v.len() != 12 {
        return Err(Error::bad_file(
            path,
            format!("{} numbers, not a 4x4 (or 3x4) matrix", v.len()),
        ));
    }
    let last = if v.len() == 16 {
        [v[12], v[13], v[14], v[15]]
    } else {
        [0.0, 0.0, 0.0, 1.0]
    };
    Se3::from_rows([
        [v[0], v[1], v[2], v[3]],
        [v[4], v[5], v[6], v[7]],
        [v[8], v[9], v[10], v[11]],
        last,
    ])
    .ok_or_else(|| {
        Error::bad_file(
            path,
            "not a rigid transform (rotation not orthonormal, or last row not 0 0 0 1)",
        )
    })
}

/// Read the pair in `dir`.
pub fn read_scan_pair(dir: &Path) -> Result<ScanPair> {
    let read = |name: &str| -> Result<Vec<DVec3>> {
        Ok(read_scan(&dir.join(name))?
            .cloud
            .points
            .iter()
            .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .filter(|p| p.is_finite())
            .collect())
    };
    Ok(ScanPair {
        source: read("source.ply")?,
        target: read("target.ply")?,
        target_from_source: read_matrix(&dir.join("T_target_source.txt"))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_parse_and_bad_ones_name_the_file() {
        let dir = std::env::temp_dir().join(format!("omnisplat-pair-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("T.txt");
        std::fs::write(&p, "1 0 0 0.5\n0 1 0 0.1\n0 0 1 -0.2\n0 0 0 1\n").unwrap();
        let t = read_matrix(&p).unwrap();
        assert!((t.translation - DVec3::new(0.5, 0.1, -0.2)).length() < 1e-12);
        std::fs::write(&p, "1 0 0 0.5\n0 1 0").unwrap();
        let e = read_matrix(&p).unwrap_err().to_string();
        assert!(e.contains("T.txt") && e.contains("7 numbers"), "{e}");
        std::fs::write(&p, "1 0 0 x\n0 1 0 0\n0 0 1 0\n0 0 0 1").unwrap();
        assert!(read_matrix(&p)
            .unwrap_err()
            .to_string()
            .contains("not a 4x4"));
        std::fs::write(&p, "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1").unwrap();
        assert!(read_matrix(&p).unwrap_err().to_string().contains("rigid"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
