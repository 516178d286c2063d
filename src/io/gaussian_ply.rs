//! 3D Gaussian Splatting assets in the PLY layout of the original 3DGS
//! implementation (graphdeco-inria `GaussianModel.save_ply` / `load_ply`),
//! which gsplat, Brush and the common viewers also read:
//!
//! ```text
//! x y z nx ny nz f_dc_0..2 f_rest_0..M-1 opacity scale_0..2 rot_0..3
//! ```
//!
//! one `vertex` element, every property `float`, binary little endian.
//! `M = 3 ((d+1)^2 - 1)` for SH degree `d` (45 at degree 3, none at 0);
//! `f_rest` is channel-major (all red coefficients, then green, then blue),
//! opacity is stored before the sigmoid, scales as their natural log, the
//! rotation as a quaternion w x y z (not necessarily normalised: the
//! renderer normalises). Normals are written as zeros, as the original does.
//!
//! [`GaussianCloud::from_coloured_points`] is the original's
//! `create_from_pcd`: colours as the SH DC term, higher coefficients zero,
//! each Gaussian isotropic with the root of the mean squared distance to its
//! three nearest neighbours as scale, opacity 0.1, identity rotation.

use std::io::Write as _;
use std::path::Path;

use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::atomic::write_atomic_with;

/// The zeroth spherical-harmonic basis constant, `1 / (2 sqrt(pi))`.
pub const SH_C0: f64 = 0.28209479177387814;
/// Highest SH degree of the layout (45 `f_rest` values).
pub const MAX_SH_DEGREE: u32 = 3;
/// The opacity a new Gaussian starts with (before the inverse sigmoid).
pub const INIT_OPACITY: f64 = 0.1;
/// The original clamps the mean squared neighbour distance here (`clamp_min(
/// distCUDA2(points), 0.0000001)`), so duplicate points get a small scale
/// rather than log(0).
pub const MIN_MEAN_SQUARED_DISTANCE: f32 = 1e-7;

/// SH coefficients per colour channel beyond the DC term at `degree`.
pub fn rest_per_channel(degree: u32) -> usize {
    ((degree + 1) * (degree + 1) - 1) as usize
}

/// `ln(p / (1 - p))`, the opacity parameter of a Gaussian of opacity `p`.
pub fn inverse_sigmoid(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

/// An 8-bit colour as the SH DC term: `(c / 255 - 0.5) / C0`, so that the
/// renderer's `0.5 + C0 * dc` gives the colour back.
pub fn rgb_to_sh_dc(rgb: [u8; 3]) -> [f32; 3] {
    rgb.map(|c| ((c as f64 / 255.0 - 0.5) / SH_C0) as f32)
}

/// The colour (0..1, unclamped) of a DC term: the inverse of [`rgb_to_sh_dc`].
pub fn sh_dc_to_rgb(dc: [f32; 3]) -> [f32; 3] {
    dc.map(|v| (0.5 + SH_C0 * v as f64) as f32)
}

/// Gaussians in the layout's parameterisation, one entry per Gaussian in
/// every vector (`sh_rest`: [`GaussianCloud::rest_len`] values each).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianCloud {
    /// 0..=3: how many `f_rest` coefficients each Gaussian carries.
    pub sh_degree: u32,
    pub means: Vec<[f32; 3]>,
    /// Unused by 3DGS renderers; zeros from [`GaussianCloud::from_coloured_points`].
    pub normals: Vec<[f32; 3]>,
    /// The DC SH coefficient per channel (`f_dc_0..2`: red, green, blue).
    pub sh_dc: Vec<[f32; 3]>,
    /// Per Gaussian `3 * rest_per_channel(sh_degree)` values, channel-major
    /// as in the file: `sh_rest[i * rest_len + c * rest_per_channel + k]` is
    /// coefficient `k + 1` of channel `c`.
    pub sh_rest: Vec<f32>,
    /// Opacity before the sigmoid.
    pub opacity_logit: Vec<f32>,
    /// Natural log of the three axis scales.
    pub log_scale: Vec<[f32; 3]>,
    /// Quaternion w x y z.
    pub rotation_wxyz: Vec<[f32; 4]>,
}

impl GaussianCloud {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// `f_rest` values per Gaussian.
    pub fn rest_len(&self) -> usize {
        3 * rest_per_channel(self.sh_degree)
    }

    /// Gaussian `i`'s `f_rest` values, channel-major.
    pub fn sh_rest_of(&self, i: usize) -> &[f32] {
        let m = self.rest_len();
        &self.sh_rest[i * m..(i + 1) * m]
    }

    /// Every vector has one entry per Gaussian, and the degree is in range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.sh_degree > MAX_SH_DEGREE {
            return Err(format!(
                "SH degree {} is above {MAX_SH_DEGREE}",
                self.sh_degree
            ));
        }
        let n = self.len();
        for (what, len) in [
            ("normals", self.normals.len()),
            ("sh_dc", self.sh_dc.len()),
            ("opacity_logit", self.opacity_logit.len()),
            ("log_scale", self.log_scale.len()),
            ("rotation_wxyz", self.rotation_wxyz.len()),
        ] {
            if len != n {
                return Err(format!("{n} means but {len} {what}"));
            }
        }
        if self.sh_rest.len() != n * self.rest_len() {
            return Err(format!(
                "{} sh_rest values for {n} Gaussians of degree {} ({} each)",
                self.sh_rest.len(),
                self.sh_degree,
                self.rest_len()
            ));
        }
        Ok(())
    }

    /// The original's initialisation from a coloured point cloud (see the
    /// module docs). The scale follows `create_from_pcd` exactly: `dist2` is
    /// the mean of the squared distances to the three nearest other points
    /// (simple-knn's `distCUDA2`), clamped below at 1e-7, and every axis gets
    /// `ln(sqrt(dist2))`. With fewer than three other points the mean is
    /// over those there are, and a lone point gets the clamp (simple-knn
    /// would average in `FLT_MAX`).
    pub fn from_coloured_points(
        compute: &Compute,
        points: &[[f32; 3]],
        rgb: &[[u8; 3]],
        sh_degree: u32,
    ) -> Result<GaussianCloud> {
        if sh_degree > MAX_SH_DEGREE {
            return Err(Error::InvalidArgument(format!(
                "SH degree {sh_degree} is above {MAX_SH_DEGREE}"
            )));
        }
        if points.len() != rgb.len() {
            return Err(Error::InvalidArgument(format!(
                "{} points but {} colours",
                points.len(),
                rgb.len()
            )));
        }
        let n = points.len();
        let nearest = crate::geometry::nearest::nearest_others(compute, points, 3)?;
        let log_scale = (0..n)
            .map(|i| {
                let (mut sum, mut m) = (0f32, 0u32);
                for (_, d2) in nearest.of(i) {
                    sum += d2;
                    m += 1;
                }
                let mean = if m == 0 { 0.0 } else { sum / m as f32 };
                let s = mean.max(MIN_MEAN_SQUARED_DISTANCE).sqrt().ln();
                [s; 3]
            })
            .collect();
        let cloud = GaussianCloud {
            sh_degree,
            means: points.to_vec(),
            normals: vec![[0.0; 3]; n],
            sh_dc: rgb.iter().map(|&c| rgb_to_sh_dc(c)).collect(),
            sh_rest: vec![0.0; n * 3 * rest_per_channel(sh_degree)],
            opacity_logit: vec![inverse_sigmoid(INIT_OPACITY) as f32; n],
            log_scale,
            rotation_wxyz: vec![[1.0, 0.0, 0.0, 0.0]; n],
        };
        Ok(cloud)
    }
}

/// The layout's property names at `degree`, in file order.
pub fn property_names(degree: u32) -> Vec<String> {
    let mut names: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.extend((0..3).map(|i| format!("f_dc_{i}")));
    names.extend((0..3 * rest_per_channel(degree)).map(|i| format!("f_rest_{i}")));
    names.push("opacity".into());
    names.extend((0..3).map(|i| format!("scale_{i}")));
    names.extend((0..4).map(|i| format!("rot_{i}")));
    names
}

/// The header the original writes (through plyfile) for `n` Gaussians.
pub fn header(degree: u32, n: usize) -> String {
    let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
    for name in property_names(degree) {
        h.push_str(&format!("property float {name}\n"));
    }
    h.push_str("end_header\n");
    h
}

/// Write `cloud` to `path` atomically; returns the file's size in bytes.
pub fn write_gaussian_ply(path: &Path, cloud: &GaussianCloud) -> Result<u64> {
    cloud
        .validate()
        .map_err(|e| Error::InvalidArgument(format!("{}: {e}", path.display())))?;
    let head = header(cloud.sh_degree, cloud.len());
    let floats = property_names(cloud.sh_degree).len();
    write_atomic_with(path, |w| {
        w.write_all(head.as_bytes())?;
        let mut row: Vec<u8> = Vec::with_capacity(floats * 4);
        for i in 0..cloud.len() {
            row.clear();
            let mut put = |v: f32| row.extend_from_slice(&v.to_le_bytes());
            cloud.means[i].into_iter().for_each(&mut put);
            cloud.normals[i].into_iter().for_each(&mut put);
            cloud.sh_dc[i].into_iter().for_each(&mut put);
            cloud.sh_rest_of(i).iter().copied().for_each(&mut put);
            put(cloud.opacity_logit[i]);
            cloud.log_scale[i].into_iter().for_each(&mut put);
            cloud.rotation_wxyz[i].into_iter().for_each(&mut put);
            w.write_all(&row)?;
        }
        Ok(())
    })?;
    Ok((head.len() + cloud.len() * floats * 4) as u64)
}

/// Byte size of a PLY scalar type, by any of its two names.
fn scalar_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "char" | "int8" | "uchar" | "uint8" => 1,
        "short" | "int16" | "ushort" | "uint16" => 2,
        "int" | "int32" | "uint" | "uint32" | "float" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

/// Read a 3DGS PLY. Properties are found by name, as the original's
/// `load_ply` does, so extra scalar properties are skipped and the order
/// may differ; the layout's properties must be `float`, the file binary
/// little endian with the `vertex` element first, and the `f_rest` count
/// that of a degree 0..=3. Normals are optional (zeros when absent).
pub fn read_gaussian_ply(path: &Path) -> Result<GaussianCloud> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |problem: String| Error::bad_file(path, problem);
    // Header lines up to `end_header`.
    let mut lines = Vec::new();
    let mut pos = 0;
    loop {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e)
            .ok_or_else(|| bad("PLY header has no end_header line".into()))?;
        let line = std::str::from_utf8(&bytes[pos..end])
            .map_err(|_| bad(format!("PLY header line {} is not text", lines.len() + 1)))?
            .trim()
            .to_string();
        pos = end + 1;
        if line == "end_header" {
            break;
        }
        lines.push(line);
    }
    if lines.first().map(String::as_str) != Some("ply") {
        return Err(bad("not a PLY file (it does not start with 'ply')".into()));
    }
    let mut format = None;
    let mut vertices: Option<usize> = None;
    let mut in_vertex = false;
    let mut elements_before = 0;
    let mut elements = 0;
    // (name, offset in the row, is float)
    let mut props: Vec<(String, usize, bool)> = Vec::new();
    let mut stride = 0usize;
    for (no, line) in lines.iter().enumerate().skip(1) {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _] => format = Some(f.to_string()),
            ["element", name, count] => {
                elements += 1;
                in_vertex = *name == "vertex";
                if in_vertex {
                    if vertices.is_some() {
                        return Err(bad("two vertex elements".into()));
                    }
                    vertices = Some(
                        count
                            .parse()
                            .map_err(|_| bad(format!("vertex count '{count}' is not a number")))?,
                    );
                } else if vertices.is_none() {
                    elements_before += 1;
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err(bad(format!(
                    "header line {}: a list property in the vertex element is not 3DGS",
                    no + 1
                )))
            }
            ["property", ty, name] if in_vertex => {
                let size = scalar_size(ty).ok_or_else(|| {
                    bad(format!("header line {}: unknown PLY type '{ty}'", no + 1))
                })?;
                props.push((name.to_string(), stride, matches!(*ty, "float" | "float32")));
                stride += size;
            }
            ["property", ..] => {}
            _ => return Err(bad(format!("header line {} is not PLY: '{line}'", no + 1))),
        }
    }
    match format.as_deref() {
        Some("binary_little_endian") => {}
        Some(other) => {
            return Err(bad(format!(
                "PLY format {other}: a 3DGS asset is binary_little_endian"
            )))
        }
        None => return Err(bad("PLY header has no format line".into())),
    }
    let n = vertices.ok_or_else(|| bad("no vertex element".into()))?;
    if elements_before > 0 {
        return Err(bad("the vertex element is not the first element".into()));
    }
    let offset_of = |name: &str| -> Result<Option<usize>> {
        match props.iter().find(|p| p.0 == name) {
            Some((_, off, true)) => Ok(Some(*off)),
            Some(_) => Err(bad(format!("property {name} is not float"))),
            None => Ok(None),
        }
    };
    let required = |name: &str| -> Result<usize> {
        offset_of(name)?.ok_or_else(|| bad(format!("no property {name}: not a 3DGS PLY")))
    };
    let rest_count = props.iter().filter(|p| p.0.starts_with("f_rest_")).count();
    let sh_degree = (0..=MAX_SH_DEGREE)
        .find(|&d| 3 * rest_per_channel(d) == rest_count)
        .ok_or_else(|| {
            bad(format!(
                "{rest_count} f_rest properties: not the 0, 9, 24 or 45 of SH degree 0 to 3"
            ))
        })?;
    // Offsets of a group of properties, all required.
    fn all<const N: usize>(
        names: [&str; N],
        required: impl Fn(&str) -> Result<usize>,
    ) -> Result<[usize; N]> {
        let mut out = [0; N];
        for (o, name) in out.iter_mut().zip(names) {
            *o = required(name)?;
        }
        Ok(out)
    }
    let xyz = all(["x", "y", "z"], required)?;
    let dc = all(["f_dc_0", "f_dc_1", "f_dc_2"], required)?;
    let scale = all(["scale_0", "scale_1", "scale_2"], required)?;
    let rot = all(["rot_0", "rot_1", "rot_2", "rot_3"], required)?;
    let opacity = required("opacity")?;
    let rest: Vec<usize> = (0..rest_count)
        .map(|i| required(&format!("f_rest_{i}")))
        .collect::<Result<_>>()?;
    let normal = match (offset_of("nx")?, offset_of("ny")?, offset_of("nz")?) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        (None, None, None) => None,
        _ => return Err(bad("only some of nx ny nz are present".into())),
    };
    let body = &bytes[pos..];
    let need = n
        .checked_mul(stride)
        .ok_or_else(|| bad(format!("{n} vertices overflow")))?;
    // With the vertex element alone nothing may follow it; later elements
    // (faces, say) are left unread.
    if body.len() < need || (elements == 1 && body.len() != need) {
        return Err(bad(format!(
            "{n} vertices of {stride} bytes need {need} bytes after the header, found {}",
            body.len()
        )));
    }
    let f = |row: &[u8], off: usize| {
        f32::from_le_bytes([row[off], row[off + 1], row[off + 2], row[off + 3]])
    };
    let mut cloud = GaussianCloud {
        sh_degree,
        ..Default::default()
    };
    for row in body[..need].chunks_exact(stride.max(1)).take(n) {
        cloud.means.push(xyz.map(|o| f(row, o)));
        cloud
            .normals
            .push(normal.map_or([0.0; 3], |o| o.map(|o| f(row, o))));
        cloud.sh_dc.push(dc.map(|o| f(row, o)));
        cloud.sh_rest.extend(rest.iter().map(|&o| f(row, o)));
        cloud.opacity_logit.push(f(row, opacity));
        cloud.log_scale.push(scale.map(|o| f(row, o)));
        cloud.rotation_wxyz.push(rot.map(|o| f(row, o)));
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(degree: u32, n: usize) -> GaussianCloud {
        let m = 3 * rest_per_channel(degree);
        let v = |i: usize, j: usize| (i * 100 + j) as f32 * 0.01 - 1.5;
        GaussianCloud {
            sh_degree: degree,
            means: (0..n).map(|i| [v(i, 0), v(i, 1), v(i, 2)]).collect(),
            normals: (0..n).map(|i| [v(i, 3), 0.0, -v(i, 4)]).collect(),
            sh_dc: (0..n).map(|i| [v(i, 5), v(i, 6), v(i, 7)]).collect(),
            sh_rest: (0..n)
                .flat_map(|i| (0..m).map(move |j| v(i, 10 + j)))
                .collect(),
            opacity_logit: (0..n).map(|i| v(i, 8)).collect(),
            log_scale: (0..n).map(|i| [v(i, 9), -3.0, f32::MIN_POSITIVE]).collect(),
            rotation_wxyz: (0..n).map(|i| [1.0, v(i, 1), 0.0, -0.5]).collect(),
        }
    }

    #[test]
    fn every_degree_round_trips_exactly_with_the_original_property_count() {
        let dir = tempfile::tempdir().unwrap();
        for (degree, rest) in [(0, 0), (1, 9), (2, 24), (3, 45)] {
            assert_eq!(3 * rest_per_channel(degree), rest);
            assert_eq!(property_names(degree).len(), 17 + rest);
            for n in [0, 1, 7] {
                let c = sample(degree, n);
                let p = dir.path().join(format!("d{degree}_{n}.ply"));
                let bytes = write_gaussian_ply(&p, &c).unwrap();
                assert_eq!(bytes, std::fs::metadata(&p).unwrap().len());
                assert_eq!(read_gaussian_ply(&p).unwrap(), c, "degree {degree}, {n}");
            }
        }
    }

    #[test]
    fn colours_and_opacity_follow_the_original_formulas() {
        assert!((inverse_sigmoid(0.1) - (-2.197224577336219)).abs() < 1e-12);
        for c in [0u8, 1, 127, 128, 254, 255] {
            let dc = rgb_to_sh_dc([c, c, c])[0];
            assert!((dc as f64 - (c as f64 / 255.0 - 0.5) / SH_C0).abs() < 1e-6);
            assert!((sh_dc_to_rgb([dc; 3])[0] * 255.0 - c as f32).abs() < 1e-3);
        }
    }

    #[test]
    fn init_scale_is_the_root_mean_squared_distance_to_three_neighbours() {
        // A unit-spaced row: the middle point's neighbours are at 1, 1, 2.
        let points: Vec<[f32; 3]> = (0..5).map(|i| [i as f32, 0.0, 0.0]).collect();
        let mut with_dup = points.clone();
        with_dup.extend([[10.0, 0.0, 0.0]; 4]);
        let rgb = vec![[255, 0, 128]; with_dup.len()];
        let c = GaussianCloud::from_coloured_points(&Compute::Cpu, &with_dup, &rgb, 3).unwrap();
        c.validate().unwrap();
        let want = ((1.0f32 + 1.0 + 4.0) / 3.0).sqrt().ln();
        assert!(
            (c.log_scale[2][0] - want).abs() < 1e-6,
            "{:?}",
            c.log_scale[2]
        );
        // End point: 1, 2, 3 away.
        let end = ((1.0f32 + 4.0 + 9.0) / 3.0).sqrt().ln();
        assert!((c.log_scale[0][2] - end).abs() < 1e-6);
        // Four coincident points: clamped, not log(0).
        let floor = MIN_MEAN_SQUARED_DISTANCE.sqrt().ln();
        assert_eq!(c.log_scale[6], [floor; 3]);
        assert_eq!(c.rotation_wxyz[0], [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(c.opacity_logit[0], inverse_sigmoid(0.1) as f32);
        assert_eq!(c.sh_rest.len(), 45 * with_dup.len());
        assert!(c.sh_rest.iter().all(|&v| v == 0.0));
        assert_eq!(c.sh_dc[0], rgb_to_sh_dc([255, 0, 128]));
        let lone =
            GaussianCloud::from_coloured_points(&Compute::Cpu, &[[1.0; 3]], &[[0; 3]], 0).unwrap();
        assert_eq!(lone.log_scale[0], [floor; 3]);
        assert!(GaussianCloud::from_coloured_points(&Compute::Cpu, &points, &rgb[..2], 3).is_err());
        assert!(GaussianCloud::from_coloured_points(&Compute::Cpu, &points, &rgb[..5], 4).is_err());
    }

    #[test]
    fn reads_by_name_and_refuses_what_is_not_a_3dgs_ply() {
        let dir = tempfile::tempdir().unwrap();
        let c = sample(1, 3);
        let p = dir.path().join("a.ply");
        write_gaussian_ply(&p, &c).unwrap();
        let good = std::fs::read(&p).unwrap();
        let head_len = header(1, 3).len();
        let err = |bytes: &[u8]| {
            let q = dir.path().join("bad.ply");
            std::fs::write(&q, bytes).unwrap();
            let e = read_gaussian_ply(&q).unwrap_err().to_string();
            assert!(e.contains("bad.ply"), "{e}");
            e
        };
        let replace = |from: &str, to: &str| {
            let h = header(1, 3).replace(from, to);
            let mut b = h.into_bytes();
            b.extend_from_slice(&good[head_len..]);
            b
        };
        assert!(err(&good[..good.len() - 1]).contains("need"));
        assert!(err(&replace("binary_little_endian", "ascii")).contains("ascii"));
        assert!(err(&replace("property float opacity\n", "")).contains("opacity"));
        assert!(err(&replace("property float f_rest_8\n", "")).contains("8 f_rest"));
        assert!(err(&replace("float scale_1", "double scale_1")).contains("scale_1"));
        assert!(err(b"plx\nend_header\n").contains("not a PLY"));
        assert!(err(b"ply\nformat binary_little_endian 1.0\n").contains("end_header"));
        // Normals may be absent; an extra property is skipped by its size.
        let mut b = header(0, 1)
            .replace(
                "property float nx\nproperty float ny\nproperty float nz\n",
                "",
            )
            .replace("end_header", "property uchar flag\nend_header")
            .into_bytes();
        let values: Vec<f32> = (0..14).map(|i| i as f32).collect();
        for v in &values {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.push(7);
        let q = dir.path().join("extra.ply");
        std::fs::write(&q, &b).unwrap();
        let r = read_gaussian_ply(&q).unwrap();
        assert_eq!(r.sh_degree, 0);
        assert_eq!(r.means[0], [0.0, 1.0, 2.0]);
        assert_eq!(r.normals[0], [0.0; 3]);
        assert_eq!(r.sh_dc[0], [3.0, 4.0, 5.0]);
        assert_eq!(r.opacity_logit[0], 6.0);
        assert_eq!(r.rotation_wxyz[0], [10.0, 11.0, 12.0, 13.0]);
    }
}
