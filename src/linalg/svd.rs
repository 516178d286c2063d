//! The 3x3 singular value decomposition with proper rotations, and the
//! Kabsch / Wahba rotation built on it: the essential-matrix projection and
//! decomposition, P3P's and the relative pose's alignments use it.

use glam::{DMat3, DVec3};

/// SVD `m = U diag(s) V^T` with `U`, `V` proper rotations (det +1) and
/// `s[0] >= s[1] >= |s[2]|` (the last up to rounding: `s[2]` is measured as
/// `u3 . m v3`, not sorted); the sign of `det(m)` is carried by `s[2]`.
///
/// Entries of `m` from about 1e-150 to 1e75 are handled alike. Beyond 1e75
/// the rotation test's product of squared column norms overflows and the
/// columns are left as they are (a wrong result); every caller's matrix
/// (unit-norm essential matrices, correlations of metric points) is far
/// inside the range, and guarding it would change nothing for them.
///
/// One-sided (Hestenes) Jacobi: plane rotations on the right orthogonalise
/// the columns of `m`, whose norms are then the singular values. Unlike an
/// eigen decomposition of `m^T m` this does not square the condition
/// number, which matters for thin triangles (a P3P sample of nearly
/// collinear points) where `s[1] << s[0]`.
pub fn svd3(m: &DMat3) -> (DMat3, [f64; 3], DMat3) {
    let mut a = [m.x_axis, m.y_axis, m.z_axis];
    let mut v = [DVec3::X, DVec3::Y, DVec3::Z];
    for _sweep in 0..40 {
        let mut rotated = false;
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            let alpha = a[p].length_squared();
            let beta = a[q].length_squared();
            let gamma = a[p].dot(a[q]);
            if gamma.abs() <= 1e-17 * (alpha * beta).sqrt() || gamma == 0.0 {
                continue;
            }
            rotated = true;
            let zeta = (beta - alpha) / (2.0 * gamma);
            let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
            let c = 1.0 / (1.0 + t * t).sqrt();
            let s = c * t;
            let (ap, aq) = (a[p], a[q]);
            a[p] = ap * c - aq * s;
            a[q] = ap * s + aq * c;
            let (vp, vq) = (v[p], v[q]);
            v[p] = vp * c - vq * s;
            v[q] = vp * s + vq * c;
        }
        if !rotated {
            break;
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| a[j].length_squared().total_cmp(&a[i].length_squared()));
    let [i1, i2, i3] = order;
    let (s1, s2) = (a[i1].length(), a[i2].length());
    let v1 = v[i1];
    let v2 = v[i2];
    // Keep V proper; the third singular value takes the sign instead.
    let v3 = if v1.cross(v2).dot(v[i3]) < 0.0 {
        -v[i3]
    } else {
        v[i3]
    };
    let u1 = if s1 > 1e-300 { a[i1] / s1 } else { DVec3::X };
    let u2 = if s2 > 1e-300 * s1.max(1.0) && s2 > 1e-14 * s1 {
        let w = a[i2] / s2;
        (w - u1 * u1.dot(w)).normalize_or_zero()
    } else {
        DVec3::ZERO
    };
    let u2 = if u2 == DVec3::ZERO {
        u1.any_orthonormal_vector()
    } else {
        u2
    };
    let u3 = u1.cross(u2);
    let s3 = u3.dot(*m * v3);
    (
        DMat3::from_cols(u1, u2, u3),
        [s1, s2, s3],
        DMat3::from_cols(v1, v2, v3),
    )
}

/// The rotation `R` maximising `sum dst_i . (R src_i)` given the correlation
/// `m = sum dst_i src_i^T` (Kabsch / Wahba): `R = U V^T` of the proper SVD.
pub fn rotation_from_correlation(m: &DMat3) -> DMat3 {
    let (u, _, v) = svd3(m);
    u * v.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    fn rot(w: DVec3) -> DMat3 {
        DMat3::from_quat(DQuat::from_scaled_axis(w))
    }

    /// U and V proper rotations, `U diag(s) Vᵀ = m` within `tol * |m|`, and
    /// `s[0] >= s[1] >= |s[2]|`.
    fn check(m: &DMat3, tol: f64) -> [f64; 3] {
        let (u, s, v) = svd3(m);
        for r in [u, v] {
            assert!((r.determinant() - 1.0).abs() < 1e-12, "{r}");
            let e = r.transpose() * r - DMat3::IDENTITY;
            assert!(e.abs_diff_eq(DMat3::ZERO, 1e-12), "not orthonormal: {r}");
        }
        let back = u * DMat3::from_diagonal(DVec3::from_array(s)) * v.transpose();
        let norm = m.to_cols_array().iter().fold(0.0f64, |a, x| a.max(x.abs()));
        assert!(
            (back - *m).abs_diff_eq(DMat3::ZERO, tol * norm),
            "{m} vs {back}"
        );
        assert!(s[0] >= s[1] && s[1] >= s[2].abs() - 1e-15 * s[0], "{s:?}");
        s
    }

    #[test]
    fn svd3_is_proper_and_reconstructs() {
        let r1 = rot(DVec3::new(0.3, -1.2, 0.5));
        let r2 = rot(DVec3::new(-2.0, 0.1, 0.7));
        for s in [[3.0, 2.0, 1.0], [2.0, 2.0, 0.0], [5.0, 1.0, -0.5]] {
            let m = r1 * DMat3::from_diagonal(DVec3::from_array(s)) * r2.transpose();
            let (u, got, v) = svd3(&m);
            assert!((u.determinant() - 1.0).abs() < 1e-12);
            assert!((v.determinant() - 1.0).abs() < 1e-12);
            let back = u * DMat3::from_diagonal(DVec3::from_array(got)) * v.transpose();
            assert!((back - m).abs_diff_eq(DMat3::ZERO, 1e-9), "{s:?}");
            for k in 0..3 {
                assert!((got[k] - s[k]).abs() < 1e-9, "{s:?} {got:?}");
            }
        }
        let fit =
            rotation_from_correlation(&(r1 * DMat3::from_diagonal(DVec3::new(4.0, 3.0, 0.0))));
        assert!(fit.abs_diff_eq(r1, 1e-9));
    }

    #[test]
    fn identity_zero_and_reflections() {
        let (u, s, v) = svd3(&DMat3::IDENTITY);
        assert_eq!(s, [1.0, 1.0, 1.0]);
        assert!((u * v.transpose()).abs_diff_eq(DMat3::IDENTITY, 1e-15));
        // Zero: singular values zero, still proper rotations.
        let s = check(&DMat3::ZERO, 0.0);
        assert_eq!(s, [0.0, 0.0, 0.0]);
        // A reflection: det(m) < 0 is carried by s[2], U and V stay proper.
        let m = rot(DVec3::new(0.4, 0.2, -0.9)) * DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0));
        let s = check(&m, 1e-12);
        assert!(
            (s[0] - 1.0).abs() < 1e-12 && (s[2] + 1.0).abs() < 1e-12,
            "{s:?}"
        );
        // Kabsch never returns a reflection.
        let r = rotation_from_correlation(&m);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rank_deficient_input() {
        let r1 = rot(DVec3::new(1.0, 0.5, -0.2));
        let r2 = rot(DVec3::new(-0.3, 2.0, 0.1));
        // Rank 1 and rank 2 (a thin P3P triangle has s[1] << s[0]).
        for d in [
            DVec3::new(2.0, 0.0, 0.0),
            DVec3::new(2.0, 1e-9, 0.0),
            DVec3::new(1.0, 1e-7, 1e-12),
        ] {
            let m = r1 * DMat3::from_diagonal(d) * r2.transpose();
            let s = check(&m, 1e-14);
            for k in 0..3 {
                assert!((s[k] - d[k]).abs() < 1e-15 * d.x + 1e-6 * d[k], "{d} {s:?}");
            }
        }
        // The left null vector of a rank-2 matrix is U's last column.
        let m = r1 * DMat3::from_diagonal(DVec3::new(1.0, 1.0, 0.0)) * r2.transpose();
        let (u, _, _) = svd3(&m);
        assert!((m.transpose() * u.z_axis).length() < 1e-14);
    }

    #[test]
    fn extreme_scales() {
        let r1 = rot(DVec3::new(0.3, -1.2, 0.5));
        let r2 = rot(DVec3::new(-2.0, 0.1, 0.7));
        // The documented range (see `svd3`).
        for scale in [1e-150, 1e75] {
            let d = DVec3::new(3.0, 2.0, 1.0) * scale;
            let m = r1 * DMat3::from_diagonal(d) * r2.transpose();
            let s = check(&m, 1e-13);
            for k in 0..3 {
                assert!(
                    (s[k] / scale - d[k] / scale).abs() < 1e-12,
                    "{scale}: {s:?}"
                );
            }
            assert!(rotation_from_correlation(&m).abs_diff_eq(r1 * r2.transpose(), 1e-12));
        }
    }
}
