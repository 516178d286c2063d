#![allow(clippy::needless_range_loop)] // matrix code reads best indexed

//! Small dense linear algebra for 6-DoF problems: a symmetric eigen
//! decomposition (cyclic Jacobi), enough to solve Gauss-Newton steps and to
//! see which directions the geometry does not constrain.

pub type Mat6 = [[f64; 6]; 6];
pub type Vec6 = [f64; 6];

/// Eigenvalues (ascending) and eigenvectors (columns of the returned matrix).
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

/// Solve `a x = b` in the eigen basis, dropping directions whose eigenvalue
/// is below `ratio` times the largest (those stay at 0: the prior holds).
/// Returns the solution, how many directions were dropped, and a bit mask
/// of the axis each dropped eigenvector is dominated by (bit k: unknown k).
pub fn solve_well_conditioned(a: &Mat6, b: &Vec6, ratio: f64) -> (Vec6, usize, u8) {
    let (values, vectors) = symmetric_eigen(a);
    let max = values[5].max(1e-300);
    let mut x = [0.0; 6];
    let mut dropped = 0;
    let mut axes = 0u8;
    for k in 0..6 {
        if values[k] <= ratio * max {
            dropped += 1;
            axes |= 1 << dominant_axis(&vectors, k);
            continue;
        }
        let proj: f64 = (0..6).map(|r| vectors[r][k] * b[r]).sum();
        for r in 0..6 {
            x[r] += vectors[r][k] * proj / values[k];
        }
    }
    (x, dropped, axes)
}

/// The row of the largest magnitude in column `k` (lowest row on ties).
pub fn dominant_axis(vectors: &Mat6, k: usize) -> usize {
    (0..6).fold(0, |best, r| {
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

    #[test]
    fn eigen_decomposition_reconstructs_the_matrix() {
        let mut a = [[0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = 1.0 / (1.0 + i as f64 + j as f64) + if i == j { 2.0 } else { 0.0 };
            }
        }
        let (l, v) = symmetric_eigen(&a);
        for i in 0..6 {
            for j in 0..6 {
                let r: f64 = (0..6).map(|k| v[i][k] * l[k] * v[j][k]).sum();
                assert!((r - a[i][j]).abs() < 1e-10);
            }
        }
        assert!(l.windows(2).all(|w| w[0] <= w[1]));
        let b = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let (x, dropped, axes) = solve_well_conditioned(&a, &b, 1e-12);
        assert_eq!((dropped, axes), (0, 0));
        for i in 0..6 {
            let ax: f64 = (0..6).map(|j| a[i][j] * x[j]).sum();
            assert!((ax - b[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn unconstrained_directions_are_dropped() {
        let mut a = [[0.0; 6]; 6];
        for (i, row) in a.iter_mut().enumerate().take(5) {
            row[i] = 1.0;
        }
        let (x, dropped, axes) = solve_well_conditioned(&a, &[1.0; 6], 1e-6);
        assert_eq!((dropped, axes), (1, 1 << 5));
        assert_eq!(x[5], 0.0);
        assert!((x[0] - 1.0).abs() < 1e-12);
    }
}
