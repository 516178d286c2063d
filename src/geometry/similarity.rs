//! Similarity transforms `S_a_b = (s, R, t)`, `p_a = s R p_b + t`, and their
//! closed-form least-squares fit to point pairs.
//!
//! Monocular SfM knows its world only up to a similarity, so every
//! comparison with a metric reference (ground truth, the LiDAR map) goes
//! through one of these.

use glam::{DMat3, DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::linalg::symmetric_eigen;

/// In files a similarity is `{"scale": s, "rotation_wxyz": [w, x, y, z],
/// "translation": [x, y, z]}`, the pose's form with its scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(into = "Sim3File", try_from = "Sim3File")]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: DQuat,
    pub translation: DVec3,
}

#[derive(Serialize, Deserialize)]
struct Sim3File {
    scale: f64,
    rotation_wxyz: [f64; 4],
    translation: [f64; 3],
}

impl From<Sim3> for Sim3File {
    fn from(s: Sim3) -> Self {
        let q = s.rotation;
        Sim3File {
            scale: s.scale,
            rotation_wxyz: [q.w, q.x, q.y, q.z],
            translation: s.translation.to_array(),
        }
    }
}

impl TryFrom<Sim3File> for Sim3 {
    type Error = String;
    fn try_from(f: Sim3File) -> Result<Self, String> {
        if !(f.scale.is_finite() && f.scale > 0.0) {
            return Err(format!("scale {} is not a positive number", f.scale));
        }
        if !f.translation.iter().all(|v| v.is_finite()) {
            return Err("translation is not finite".into());
        }
        let [w, x, y, z] = f.rotation_wxyz;
        let norm = (w * w + x * x + y * y + z * z).sqrt();
        if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3) {
            return Err(format!(
                "rotation_wxyz has norm {norm}, not a unit quaternion"
            ));
        }
        Ok(Sim3 {
            scale: f.scale,
            rotation: DQuat::from_xyzw(x, y, z, w).normalize(),
            translation: DVec3::from_array(f.translation),
        })
    }
}

impl Sim3 {
    pub const IDENTITY: Sim3 = Sim3 {
        scale: 1.0,
        rotation: DQuat::IDENTITY,
        translation: DVec3::ZERO,
    };

    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }

    /// The rigid transform as a similarity of scale 1.
    pub fn from_se3(t: &crate::geometry::pose::Se3) -> Sim3 {
        Sim3 {
            scale: 1.0,
            rotation: t.rotation,
            translation: t.translation,
        }
    }

    /// `self * other`: first `other`, then `self` (`S_a_c = S_a_b * S_b_c`).
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * other.scale,
            rotation: (self.rotation * other.rotation).normalize(),
            translation: self.scale * (self.rotation * other.translation) + self.translation,
        }
    }

    pub fn inverse(&self) -> Sim3 {
        let r = self.rotation.inverse();
        Sim3 {
            scale: 1.0 / self.scale,
            rotation: r,
            translation: -(r * self.translation) / self.scale,
        }
    }
}

/// The similarity minimising `Σ |dst_i − (s R src_i + t)|²`, or None for
/// fewer than three pairs, mismatched lengths, non-finite input, or points
/// that do not span a plane (rotation about their line is then undefined).
///
/// Rotation by Horn's quaternion method (the top eigenvector of a 4x4
/// symmetric matrix: no SVD and no reflection case to patch), then
/// Umeyama's scale `s = Σ d'·R s' / Σ |s'|²` and `t = d̄ − s R s̄`.
pub fn align_points(src: &[DVec3], dst: &[DVec3]) -> Option<Sim3> {
    let (q, cs, cd, var_src) = horn_rotation(src, dst)?;
    let r = DMat3::from_quat(q);
    let mut num = 0.0;
    for (s, d) in src.iter().zip(dst) {
        num += (*d - cd).dot(r * (*s - cs));
    }
    let scale = num / var_src;
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    Some(Sim3 {
        scale,
        rotation: q,
        translation: cd - scale * (r * cs),
    })
}

/// The rigid motion (no scale: Umeyama's with `s = 1`) minimising
/// `Σ |dst_i − (R src_i + t)|²`; None where [`align_points`] is. The
/// rotation is the similarity's (the best rotation does not depend on the
/// scale), so this is the SE(3) alignment of trajectory evaluation.
pub fn align_points_rigid(src: &[DVec3], dst: &[DVec3]) -> Option<crate::geometry::pose::Se3> {
    let (q, cs, cd, _) = horn_rotation(src, dst)?;
    Some(crate::geometry::pose::Se3::new(q, cd - q * cs))
}

/// Horn's rotation of `src` onto `dst` about their centroids, the
/// centroids, and the spread of `src` (see [`align_points`]).
fn horn_rotation(src: &[DVec3], dst: &[DVec3]) -> Option<(DQuat, DVec3, DVec3, f64)> {
    if src.len() != dst.len() || src.len() < 3 {
        return None;
    }
    if !src.iter().chain(dst).all(|p| p.is_finite()) {
        return None;
    }
    let n = src.len() as f64;
    let cs = src.iter().sum::<DVec3>() / n;
    let cd = dst.iter().sum::<DVec3>() / n;
    // m[i][j] = Σ s'_i d'_j
    let mut m = [[0.0f64; 3]; 3];
    let mut var_src = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (s, d) = (*s - cs, *d - cd);
        var_src += s.length_squared();
        let (sa, da) = (s.to_array(), d.to_array());
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += sa[i] * da[j];
            }
        }
    }
    if var_src < 1e-24 {
        return None;
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = m;
    let k = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (values, vectors) = symmetric_eigen::<4>(&k);
    // Collinear points leave the top eigenvalue degenerate.
    let spread = values[3] - values[2];
    if spread.is_nan() || spread <= 1e-12 * values[3].abs().max(1e-300) {
        return None;
    }
    let q =
        DQuat::from_xyzw(vectors[1][3], vectors[2][3], vectors[3][3], vectors[0][3]).normalize();
    Some((q, cs, cd, var_src))
}

/// The similarity mapping camera poses `src` (`T_a_cam`) onto `dst`
/// (`T_b_cam`): rotation from the orientations (the normalised, sign-aligned
/// mean of `q_dst q_src⁻¹`), then scale and translation by least squares on
/// the centres given that rotation. Unlike [`align_points`] this stays
/// defined for a straight drive, whose collinear centres leave the roll
/// about the line free. None for fewer than two poses, mismatched lengths,
/// or centres that do not move.
pub fn align_poses(
    src: &[crate::geometry::pose::Se3],
    dst: &[crate::geometry::pose::Se3],
) -> Option<Sim3> {
    if src.len() != dst.len() || src.len() < 2 {
        return None;
    }
    let first = dst[0].rotation * src[0].rotation.inverse();
    let mut sum = glam::DVec4::ZERO;
    for (a, b) in src.iter().zip(dst) {
        let q = b.rotation * a.rotation.inverse();
        let q = if q.dot(first) < 0.0 { -q } else { q };
        sum += glam::DVec4::from(q);
    }
    if !(sum.is_finite() && sum.length() > 0.0) {
        return None;
    }
    let rotation = DQuat::from_vec4(sum.normalize());
    let n = src.len() as f64;
    let cs = src.iter().map(|p| p.translation).sum::<DVec3>() / n;
    let cd = dst.iter().map(|p| p.translation).sum::<DVec3>() / n;
    let (mut num, mut den) = (0.0, 0.0);
    for (a, b) in src.iter().zip(dst) {
        let r = rotation * (a.translation - cs);
        num += (b.translation - cd).dot(r);
        den += r.length_squared();
    }
    let scale = num / den;
    if !(den > 1e-24 && scale > 0.0 && scale.is_finite()) {
        return None;
    }
    Some(Sim3 {
        scale,
        rotation,
        translation: cd - scale * (rotation * cs),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<DVec3> {
        (0..20)
            .map(|i| {
                let f = i as f64;
                DVec3::new((f * 0.7).sin() * 3.0, (f * 1.3).cos() * 2.0, f * 0.25 - 1.0)
            })
            .collect()
    }

    #[test]
    fn compose_applies_right_then_left_and_file_form_round_trips() {
        let a = Sim3 {
            scale: 0.5,
            rotation: DQuat::from_rotation_z(0.7),
            translation: DVec3::new(1.0, 2.0, 3.0),
        };
        let b = Sim3 {
            scale: 3.0,
            rotation: DQuat::from_rotation_x(-1.2),
            translation: DVec3::new(-4.0, 0.5, 2.0),
        };
        let p = DVec3::new(0.3, -0.8, 1.7);
        let ab = a.compose(&b);
        assert!((ab.transform_point(p) - a.transform_point(b.transform_point(p))).length() < 1e-12);
        assert!((ab.compose(&ab.inverse()).transform_point(p) - p).length() < 1e-12);
        let json = serde_json::to_string(&ab).unwrap();
        assert!(json.contains("rotation_wxyz"), "{json}");
        let back: Sim3 = serde_json::from_str(&json).unwrap();
        assert!((back.transform_point(p) - ab.transform_point(p)).length() < 1e-12);
        let bad = json.replace(&format!("{}", ab.scale), "-1.0");
        assert!(serde_json::from_str::<Sim3>(&bad).is_err(), "{bad}");
    }

    #[test]
    fn recovers_a_known_similarity() {
        let truth = Sim3 {
            scale: 2.5,
            rotation: DQuat::from_euler(glam::EulerRot::ZYX, 2.0, -0.4, 1.1),
            translation: DVec3::new(4.0, -1.0, 0.5),
        };
        let src = cloud();
        let dst: Vec<DVec3> = src.iter().map(|p| truth.transform_point(*p)).collect();
        let s = align_points(&src, &dst).unwrap();
        assert!((s.scale - truth.scale).abs() < 1e-9);
        assert!(s.rotation.angle_between(truth.rotation) < 1e-6); // acos near 1 resolves ~1e-8
        assert!((s.translation - truth.translation).length() < 1e-9);
        let back = s.inverse();
        for (a, b) in src.iter().zip(&dst) {
            assert!((back.transform_point(*b) - *a).length() < 1e-9);
        }
    }

    #[test]
    fn recovers_a_known_rigid_motion_and_fits_the_rest_in_least_squares() {
        use crate::geometry::pose::Se3;
        let truth = Se3::new(
            DQuat::from_euler(glam::EulerRot::ZYX, 0.7, -0.2, 0.4),
            DVec3::new(-3.0, 2.0, 1.0),
        );
        let src = cloud();
        let dst: Vec<DVec3> = src.iter().map(|p| truth.transform_point(*p)).collect();
        let t = align_points_rigid(&src, &dst).unwrap();
        assert!(t.rotation.angle_between(truth.rotation) < 1e-6);
        assert!((t.translation - truth.translation).length() < 1e-9);
        // A scaled copy is not a rigid motion: no scale is fitted, and the
        // rigid fit leaves residuals that a similarity would not.
        let scaled: Vec<DVec3> = dst.iter().map(|p| *p * 1.5).collect();
        let t = align_points_rigid(&src, &scaled).unwrap();
        let rss = |f: &dyn Fn(DVec3) -> DVec3| -> f64 {
            src.iter()
                .zip(&scaled)
                .map(|(a, b)| (f(*a) - *b).length_squared())
                .sum()
        };
        let s = align_points(&src, &scaled).unwrap();
        assert!((s.scale - 1.5).abs() < 1e-9);
        assert!(rss(&|p| s.transform_point(p)) < 1e-12);
        assert!(rss(&|p| t.transform_point(p)) > 1.0);
        // The centroids still map onto each other.
        let mean = |v: &[DVec3]| v.iter().sum::<DVec3>() / v.len() as f64;
        assert!((t.transform_point(mean(&src)) - mean(&scaled)).length() < 1e-9);
        assert!(align_points_rigid(&src[..2], &scaled[..2]).is_none());
    }

    #[test]
    fn poses_on_a_straight_line_still_align() {
        use crate::geometry::pose::Se3;
        let truth = Sim3 {
            scale: 0.5,
            rotation: DQuat::from_euler(glam::EulerRot::ZYX, 0.3, 0.2, -1.0),
            translation: DVec3::new(1.0, 2.0, 3.0),
        };
        // Straight drive along x, the camera yawing a little.
        let src: Vec<Se3> = (0..6)
            .map(|i| Se3::new(DQuat::from_rotation_y(0.05 * i as f64), DVec3::X * i as f64))
            .collect();
        let dst: Vec<Se3> = src
            .iter()
            .map(|p| {
                Se3::new(
                    truth.rotation * p.rotation,
                    truth.transform_point(p.translation),
                )
            })
            .collect();
        assert!(align_points(
            &src.iter().map(|p| p.translation).collect::<Vec<_>>(),
            &dst.iter().map(|p| p.translation).collect::<Vec<_>>()
        )
        .is_none());
        let s = align_poses(&src, &dst).unwrap();
        assert!((s.scale - truth.scale).abs() < 1e-9);
        assert!(s.rotation.angle_between(truth.rotation) < 1e-6);
        assert!((s.translation - truth.translation).length() < 1e-9);
    }

    #[test]
    fn refuses_degenerate_input() {
        let line: Vec<DVec3> = (0..5).map(|i| DVec3::X * i as f64).collect();
        assert!(align_points(&line, &line).is_none());
        assert!(align_points(&cloud()[..2], &cloud()[..2]).is_none());
        assert!(align_points(&cloud(), &cloud()[..5]).is_none());
        let mut bad = cloud();
        bad[3].x = f64::NAN;
        assert!(align_points(&bad, &cloud()).is_none());
    }
}
