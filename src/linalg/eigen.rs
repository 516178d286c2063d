#![allow(clippy::needless_range_loop)] // matrix code reads best indexed

//! Symmetric eigen decomposition by cyclic Jacobi, and the least-squares
//! solve in the eigen basis that leaves poorly constrained directions at
//! zero.
//!
//! Jacobi rather than tridiagonalisation + QL: for N <= 9 it is as fast,
//! short, and accurate to the last bits for the small eigenvalues the
//! callers test (a near-zero eigenvalue is what flags a degenerate ICP
//! direction, a pure-rotation essential matrix or parallel rays).

/// Eigenvalues (ascending) and eigenvectors (columns of the returned matrix)
/// of the symmetric matrix `a` (only its symmetric part is meaningful).
///
/// Sweeps stop when the off-diagonal squared sum falls below 1e-30, or
/// after 60 sweeps (Jacobi converges quadratically: a handful suffice).
/// Ties in the eigenvalues keep the order of the converged diagonal.
///
/// The stop test is absolute, which suits every caller's matrices (entries
/// from about 1e-6 up to 1e150) but means a matrix whose off-diagonal
/// entries are all below about 1e-15 is not rotated at all: its diagonal
/// comes back as the eigenvalues. Scale such a matrix first. A relative test
/// would stop at other sweeps for the callers' matrices and so change their
/// results in the last bits, which the bit-identical artifacts would show.
pub fn symmetric_eigen<const N: usize>(a: &[[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut m = *a;
    let mut v = [[0.0; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..60 {
        let off: f64 = (0..N)
            .flat_map(|i| (0..N).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i][j] * m[i][j])
            .sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                if m[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (m[q][q] - m[p][p]) / (2.0 * m[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..N {
                    let (mkp, mkq) = (m[k][p], m[k][q]);
                    m[k][p] = c * mkp - s * mkq;
                    m[k][q] = s * mkp + c * mkq;
                }
                for k in 0..N {
                    let (mpk, mqk) = (m[p][k], m[q][k]);
                    m[p][k] = c * mpk - s * mqk;
                    m[q][k] = s * mpk + c * mqk;
                }
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..N).collect();
    order.sort_by(|&i, &j| m[i][i].total_cmp(&m[j][j]));
    let values = std::array::from_fn(|k| m[order[k]][order[k]]);
    let vectors = std::array::from_fn(|r| std::array::from_fn(|k| v[r][order[k]]));
    (values, vectors)
}

/// The result of [`solve_well_conditioned`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EigenSolve<const N: usize> {
    /// The solution, zero along every dropped direction.
    pub x: [f64; N],
    /// How many eigen directions were dropped.
    pub dropped: usize,
    /// Bit `k` set: some dropped eigenvector is dominated by unknown `k`
    /// (its largest-magnitude component, the lowest index on ties). Says
    /// which unknowns the system leaves free, e.g. ICP's axes along a
    /// corridor.
    pub dropped_axes: u32,
}

/// Solve the symmetric positive semi-definite system `a x = b` in its eigen
/// basis, dropping the directions whose eigenvalue is at most `ratio` times
/// the largest (floored at 1e-300, so a zero matrix drops everything rather
/// than dividing by zero). Dropped directions stay at zero: for a damped
/// step the current estimate (a prior, a gauge) holds there instead of
/// being pushed by noise.
///
/// This is the minimum-norm least-squares solution of the well-conditioned
/// part. Non-finite input gives a non-finite `x`; callers that can see such
/// input check it first.
pub fn solve_well_conditioned<const N: usize>(
    a: &[[f64; N]; N],
    b: &[f64; N],
    ratio: f64,
) -> EigenSolve<N> {
    const { assert!(N > 0 && N <= 32, "the axis mask is a u32") };
    let (values, vectors) = symmetric_eigen(a);
    let max = values[N - 1].max(1e-300);
    let mut x = [0.0; N];
    let mut dropped = 0;
    let mut dropped_axes = 0u32;
    for k in 0..N {
        if values[k] <= ratio * max {
            dropped += 1;
            dropped_axes |= 1 << dominant_axis(&vectors, k);
            continue;
        }
        let proj: f64 = (0..N).map(|r| vectors[r][k] * b[r]).sum();
        for r in 0..N {
            x[r] += vectors[r][k] * proj / values[k];
        }
    }
    EigenSolve {
        x,
        dropped,
        dropped_axes,
    }
}

/// The row of the largest magnitude in column `k` (lowest row on ties).
fn dominant_axis<const N: usize>(vectors: &[[f64; N]; N], k: usize) -> usize {
    (0..N).fold(0, |best, r| {
        if vectors[r][k].abs() > vectors[best][k].abs() {
            r
        } else {
            best
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `V diag(l) Vᵀ`.
    fn reconstruct<const N: usize>(l: &[f64; N], v: &[[f64; N]; N]) -> [[f64; N]; N] {
        std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..N).map(|k| v[i][k] * l[k] * v[j][k]).sum())
        })
    }

    fn assert_orthonormal<const N: usize>(v: &[[f64; N]; N], tol: f64) {
        for a in 0..N {
            for b in 0..N {
                let d: f64 = (0..N).map(|r| v[r][a] * v[r][b]).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((d - want).abs() < tol, "columns {a}, {b}: {d}");
            }
        }
    }

    /// A Hilbert-like SPD matrix plus `shift` on the diagonal.
    fn hilbert<const N: usize>(shift: f64) -> [[f64; N]; N] {
        std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                1.0 / (1.0 + i as f64 + j as f64) + if i == j { shift } else { 0.0 }
            })
        })
    }

    #[test]
    fn eigen_decomposition_reconstructs_the_matrix() {
        let a = hilbert::<6>(2.0);
        let (l, v) = symmetric_eigen(&a);
        let back = reconstruct(&l, &v);
        for i in 0..6 {
            for j in 0..6 {
                assert!((back[i][j] - a[i][j]).abs() < 1e-10);
            }
        }
        assert_orthonormal(&v, 1e-12);
        assert!(l.windows(2).all(|w| w[0] <= w[1]));
        let b = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let s = solve_well_conditioned(&a, &b, 1e-12);
        assert_eq!((s.dropped, s.dropped_axes), (0, 0));
        for i in 0..6 {
            let ax: f64 = (0..6).map(|j| a[i][j] * s.x[j]).sum();
            assert!((ax - b[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn every_size_the_solvers_use_reconstructs_and_is_orthonormal() {
        fn check<const N: usize>() {
            // Not positive definite: one negative eigenvalue (shift -0.5
            // against a Hilbert matrix whose smallest eigenvalue is tiny).
            let a = hilbert::<N>(-0.5);
            let (l, v) = symmetric_eigen(&a);
            assert_orthonormal(&v, 1e-12);
            let back = reconstruct(&l, &v);
            for i in 0..N {
                for j in 0..N {
                    assert!((back[i][j] - a[i][j]).abs() < 1e-12, "N = {N}");
                }
            }
            assert!(l.windows(2).all(|w| w[0] <= w[1]), "{l:?}");
            assert!(l[0] < 0.0);
        }
        check::<2>();
        check::<3>();
        check::<4>();
        check::<5>();
        check::<6>();
        check::<9>();
    }

    #[test]
    fn identity_and_diagonal_are_returned_as_they_are() {
        let mut id = [[0.0; 4]; 4];
        for (i, row) in id.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        let (l, v) = symmetric_eigen(&id);
        assert_eq!(l, [1.0; 4]);
        assert_eq!(v, id);
        let s = solve_well_conditioned(&id, &[1.0, -2.0, 3.0, -4.0], 1e-12);
        assert_eq!(s.x, [1.0, -2.0, 3.0, -4.0]);
        // A diagonal matrix is already converged: only the sort moves it.
        let d = [[3.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 2.0]];
        let (l, v) = symmetric_eigen(&d);
        assert_eq!(l, [-1.0, 2.0, 3.0]);
        assert_eq!(v, [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    }

    #[test]
    fn rank_deficient_input_has_an_exact_null_space() {
        // a = u uᵀ + w wᵀ in 4-D: rank 2, null space spanned by two vectors.
        let u = [1.0, 2.0, -1.0, 0.5];
        let w = [0.0, 1.0, 1.0, -3.0];
        let a: [[f64; 4]; 4] =
            std::array::from_fn(|i| std::array::from_fn(|j| u[i] * u[j] + w[i] * w[j]));
        let (l, v) = symmetric_eigen(&a);
        assert!(l[0].abs() < 1e-14 && l[1].abs() < 1e-14, "{l:?}");
        assert!(l[2] > 1.0);
        for k in 0..2 {
            let av: f64 = (0..4)
                .map(|i| (0..4).map(|j| a[i][j] * v[j][k]).sum::<f64>().powi(2))
                .sum();
            assert!(av.sqrt() < 1e-13);
        }
        // The solve keeps b's component in the range and drops the rest.
        let b: [f64; 4] = std::array::from_fn(|i| 2.0 * u[i] - w[i]);
        let s = solve_well_conditioned(&a, &b, 1e-12);
        assert_eq!(s.dropped, 2);
        for i in 0..4 {
            let ax: f64 = (0..4).map(|j| a[i][j] * s.x[j]).sum();
            assert!((ax - b[i]).abs() < 1e-12);
        }
        // Minimum norm: x has no component along the null space.
        for k in 0..2 {
            let d: f64 = (0..4).map(|r| v[r][k] * s.x[r]).sum();
            assert!(d.abs() < 1e-13);
        }
    }

    #[test]
    fn unconstrained_directions_are_dropped() {
        let mut a = [[0.0; 6]; 6];
        for (i, row) in a.iter_mut().enumerate().take(5) {
            row[i] = 1.0;
        }
        let s = solve_well_conditioned(&a, &[1.0; 6], 1e-6);
        assert_eq!((s.dropped, s.dropped_axes), (1, 1 << 5));
        assert_eq!(s.x[5], 0.0);
        assert!((s.x[0] - 1.0).abs() < 1e-12);
        // A zero matrix drops everything and divides by nothing; its
        // eigenvectors are the axes, so every axis is named.
        let s = solve_well_conditioned(&[[0.0; 3]; 3], &[1.0; 3], 1e-12);
        assert_eq!((s.x, s.dropped, s.dropped_axes), ([0.0; 3], 3, 0b111));
    }

    #[test]
    fn extreme_scales_are_relative() {
        // The same matrix scaled by 1e-6 and 1e150: eigenvalues scale,
        // eigenvectors do not, and the solve's drop test is relative.
        let a = hilbert::<5>(0.0);
        let (l1, v1) = symmetric_eigen(&a);
        for scale in [1e-6, 1e150] {
            let s: [[f64; 5]; 5] = a.map(|row| row.map(|x| x * scale));
            let (l, v) = symmetric_eigen(&s);
            for k in 0..5 {
                assert!(
                    (l[k] / scale - l1[k]).abs() < 1e-12 * l1[4],
                    "{scale}: {l:?}"
                );
                // Columns agree up to sign.
                let d: f64 = (0..5).map(|r| v[r][k] * v1[r][k]).sum();
                assert!((d.abs() - 1.0).abs() < 1e-9, "{scale}: column {k}");
            }
            let b = [1.0, 0.0, -1.0, 2.0, 0.5].map(|x| x * scale);
            let x1 = solve_well_conditioned(&a, &b.map(|x| x / scale), 1e-6);
            let xs = solve_well_conditioned(&s, &b, 1e-6);
            assert_eq!(xs.dropped, x1.dropped);
            for k in 0..5 {
                assert!((xs.x[k] - x1.x[k]).abs() < 1e-6 * (1.0 + x1.x[k].abs()));
            }
        }
        // Eigenvalues 12 orders of magnitude apart are both resolved.
        let d = [[1e6, 1e-3], [1e-3, 1e-6]];
        let (l, _) = symmetric_eigen(&d);
        assert!(
            (l[0] - (1e-6 - 1e-12)).abs() < 1e-15 && (l[1] - 1e6).abs() < 1e-9,
            "{l:?}"
        );
    }

    #[test]
    fn the_stop_test_is_absolute() {
        // Off-diagonal squared sum 2e-32 < 1e-30: returned as it is, although
        // the true eigenvalues are about -1e-16 and 1e-16 (see the doc).
        let a = [[1e-20, 1e-16], [1e-16, 2e-20]];
        let (l, v) = symmetric_eigen(&a);
        assert_eq!(l, [1e-20, 2e-20]);
        assert_eq!(v, [[1.0, 0.0], [0.0, 1.0]]);
        // Scaled up, the same matrix is decomposed.
        let (l, _) = symmetric_eigen(&a.map(|r| r.map(|x| x * 1e16)));
        assert!(
            (l[0] + 1.0).abs() < 1e-3 && (l[1] - 1.0).abs() < 1e-3,
            "{l:?}"
        );
    }
}
