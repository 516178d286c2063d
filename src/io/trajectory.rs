//! Trajectories: TUM text (`t_seconds tx ty tz qx qy qz qw`) for evaluation
//! tools, with the time written as `<seconds>.<9 digits>` so integer
//! nanoseconds survive the round trip exactly.

use std::path::Path;

use glam::{DQuat, DVec3};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;

pub fn tum_time(t_ns: i64) -> String {
    format!(
        "{}.{:09}",
        t_ns.div_euclid(1_000_000_000),
        t_ns.rem_euclid(1_000_000_000)
    )
}

pub fn to_tum(poses: &[(i64, Se3)]) -> String {
    let mut s = String::from("# t tx ty tz qx qy qz qw\n");
    for (t, p) in poses {
        let (q, v) = (p.rotation, p.translation);
        s.push_str(&format!(
            "{} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
            tum_time(*t),
            v.x,
            v.y,
            v.z,
            q.x,
            q.y,
            q.z,
            q.w
        ));
    }
    s
}

/// The pose at `t`, interpolated between a trajectory's poses (sorted by
/// time; held constant beyond its ends). None for an empty trajectory.
pub fn pose_at(trajectory: &[(i64, Se3)], t: i64) -> Option<Se3> {
    let first = trajectory.first()?;
    let last = trajectory.last()?;
    if t <= first.0 {
        return Some(first.1);
    }
    if t >= last.0 {
        return Some(last.1);
    }
    let k = trajectory.partition_point(|p| p.0 <= t);
    let (a, b) = (trajectory[k - 1], trajectory[k]);
    Some(a.1.interpolate(&b.1, (t - a.0) as f64 / (b.0 - a.0) as f64))
}

fn parse_time_ns(s: &str) -> Option<i64> {
    let (sec, frac) = s.split_once('.').unwrap_or((s, ""));
    let sec: i64 = sec.parse().ok()?;
    let mut digits: String = frac.chars().take(9).collect();
    if !digits.chars().all(|c| c.is_ascii_digit()) {
        return None;
    }
    while digits.len() < 9 {
        digits.push('0');
    }
    Some(sec * 1_000_000_000 + digits.parse::<i64>().ok()?)
}

pub fn read_tum(path: &Path) -> Result<Vec<(i64, Se3)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let bad = || {
            Error::bad_file(
                path,
                format!("line {}: expected 't tx ty tz qx qy qz qw'", n + 1),
            )
        };
        if f.len() != 8 {
            return Err(bad());
        }
        let t = parse_time_ns(f[0]).ok_or_else(bad)?;
        let v: Vec<f64> = f[1..]
            .iter()
            .map(|x| x.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad())?;
        let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
        if !(q.length() - 1.0).abs().lt(&1e-3) {
            return Err(Error::bad_file(
                path,
                format!("line {}: quaternion is not unit length", n + 1),
            ));
        }
        out.push((t, Se3::new(q, DVec3::new(v[0], v[1], v[2]))));
    }
    Ok(out)
}

/// Trajectory error of `estimate` against `truth`, both `T_world_x`; the
/// truth is first expressed relative to its own first pose, the convention
/// of an odometry run whose world is its first frame.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrajectoryError {
    pub matched: usize,
    pub ate_rmse_m: f64,
    pub final_error_m: f64,
    pub path_length_m: f64,
    /// Final position error over distance travelled, percent.
    pub drift_percent: f64,
    pub max_rotation_error_deg: f64,
}

pub fn evaluate(estimate: &[(i64, Se3)], truth: &[(i64, Se3)]) -> Option<TrajectoryError> {
    let lookup: std::collections::HashMap<i64, Se3> = truth.iter().copied().collect();
    let pairs: Vec<(Se3, Se3)> = estimate
        .iter()
        .filter_map(|(t, e)| lookup.get(t).map(|g| (*e, *g)))
        .collect();
    let first = pairs.first()?.1;
    let inv = first.inverse();
    let mut sse = 0.0;
    let mut path = 0.0;
    let mut prev: Option<DVec3> = None;
    let mut max_rot = 0.0f64;
    let mut last = 0.0;
    for (e, g) in &pairs {
        let g = inv * *g;
        let d = (e.translation - g.translation).length();
        sse += d * d;
        last = d;
        max_rot = max_rot.max(e.rotation.angle_between(g.rotation).to_degrees());
        if let Some(p) = prev {
            path += (g.translation - p).length();
        }
        prev = Some(g.translation);
    }
    Some(TrajectoryError {
        matched: pairs.len(),
        ate_rmse_m: (sse / pairs.len() as f64).sqrt(),
        final_error_m: last,
        path_length_m: path,
        drift_percent: if path > 0.0 { 100.0 * last / path } else { 0.0 },
        max_rotation_error_deg: max_rot,
    })
}

/// Absolute trajectory error after the SE(3) alignment (rotation and
/// translation, no scale) of the estimated positions onto the true ones, the
/// usual figure for odometry (evo's `ape --align`).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct AlignedError {
    pub matched: usize,
    pub rmse_m: f64,
    pub max_m: f64,
}

/// [`AlignedError`] of `estimate` against `truth`, matched by timestamp;
/// None for fewer than three matches or positions that span no plane.
pub fn evaluate_aligned(estimate: &[(i64, Se3)], truth: &[(i64, Se3)]) -> Option<AlignedError> {
    let lookup: std::collections::HashMap<i64, Se3> = truth.iter().copied().collect();
    let (est, gt): (Vec<DVec3>, Vec<DVec3>) = estimate
        .iter()
        .filter_map(|(t, e)| lookup.get(t).map(|g| (e.translation, g.translation)))
        .unzip();
    let fit = crate::geometry::similarity::align_points_rigid(&est, &gt)?;
    let errors: Vec<f64> = est
        .iter()
        .zip(&gt)
        .map(|(e, g)| (fit.transform_point(*e) - *g).length())
        .collect();
    Some(AlignedError {
        matched: errors.len(),
        rmse_m: (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt(),
        max_m: errors.iter().copied().fold(0.0, f64::max),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tum_round_trips_nanoseconds() {
        let poses = vec![
            (1_700_000_000_000_000_001i64, Se3::IDENTITY),
            (5, Se3::new(DQuat::from_rotation_z(0.3), DVec3::X)),
        ];
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.tum");
        std::fs::write(&p, to_tum(&poses)).unwrap();
        let back = read_tum(&p).unwrap();
        assert_eq!(back[0].0, poses[0].0);
        assert_eq!(back[1].0, 5);
        assert!((back[1].1.translation - DVec3::X).length() < 1e-9);
        let e = evaluate(&back, &poses).unwrap();
        assert!(e.ate_rmse_m < 1e-6 && e.matched == 2);
    }

    #[test]
    fn pose_at_interpolates_inside_and_holds_the_ends() {
        let a = Se3::new(DQuat::IDENTITY, DVec3::ZERO);
        let b = Se3::new(DQuat::from_rotation_z(0.4), DVec3::new(2.0, 0.0, 0.0));
        let t = [(100, a), (300, b)];
        let mid = pose_at(&t, 150).unwrap();
        assert!((mid.translation - DVec3::new(0.5, 0.0, 0.0)).length() < 1e-12);
        assert!((mid.rotation.angle_between(DQuat::IDENTITY) - 0.1).abs() < 1e-12);
        assert_eq!(pose_at(&t, 0).unwrap().translation, a.translation);
        assert_eq!(pose_at(&t, 999).unwrap().translation, b.translation);
        assert!(pose_at(&[], 5).is_none());
    }

    #[test]
    fn aligned_error_ignores_the_frame_and_measures_the_shape() {
        // A turning drive, and the same drive seen from another frame with
        // one pose pushed 0.3 m off.
        let truth: Vec<(i64, Se3)> = (0..20)
            .map(|i| {
                let a = i as f64 * 0.1;
                (
                    i,
                    Se3::new(
                        DQuat::from_rotation_z(a),
                        DVec3::new(5.0 * a.sin(), 5.0 * (1.0 - a.cos()), 0.1 * a),
                    ),
                )
            })
            .collect();
        let frame = Se3::new(DQuat::from_rotation_z(1.0), DVec3::new(10.0, -4.0, 2.0));
        let mut estimate: Vec<(i64, Se3)> = truth.iter().map(|(t, p)| (*t, frame * *p)).collect();
        let e = evaluate_aligned(&estimate, &truth).unwrap();
        assert!(
            e.rmse_m < 1e-9 && e.max_m < 1e-9 && e.matched == 20,
            "{e:?}"
        );
        estimate[7].1.translation += DVec3::new(0.0, 0.0, 0.3);
        let e = evaluate_aligned(&estimate, &truth).unwrap();
        assert!(
            e.max_m > 0.25 && e.max_m < 0.3 && e.rmse_m < e.max_m,
            "{e:?}"
        );
        // Unmatched timestamps are left out; too few matches: None.
        assert!(evaluate_aligned(&estimate[..2], &truth).is_none());
        let shifted: Vec<(i64, Se3)> = estimate.iter().map(|(t, p)| (t + 1000, *p)).collect();
        assert!(evaluate_aligned(&shifted, &truth).is_none());
    }
}
