#![allow(clippy::needless_range_loop)] // elimination reads best indexed

//! Gauss-Jordan elimination with partial pivoting, for the square systems
//! that are not symmetric (the 4-point homography's 8x8 system), where the
//! eigen-basis solve does not apply.

/// Solve `a x = b`. Each column's pivot is its largest-magnitude entry on or
/// below the diagonal (the last such row on ties); `None` when a pivot's
/// magnitude is below `min_pivot` (in `a`'s own units: the caller knows its
/// scale) or the solution is not finite.
pub fn solve_gauss_jordan<const N: usize>(
    mut a: [[f64; N]; N],
    mut b: [f64; N],
    min_pivot: f64,
) -> Option<[f64; N]> {
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < min_pivot {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        // Jordan: eliminate above the pivot too, so no back substitution.
        for row in 0..N {
            if row != col {
                let f = a[row][col] / a[col][col];
                for c in col..N {
                    a[row][c] -= f * a[col][c];
                }
                b[row] -= f * b[col];
            }
        }
    }
    let x: [f64; N] = std::array::from_fn(|i| b[i] / a[i][i]);
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rng::Stream;

    fn residual<const N: usize>(a: &[[f64; N]; N], x: &[f64; N], b: &[f64; N]) -> f64 {
        (0..N)
            .map(|i| ((0..N).map(|j| a[i][j] * x[j]).sum::<f64>() - b[i]).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn identity_and_random_systems_are_solved() {
        let mut id = [[0.0; 5]; 5];
        for (i, row) in id.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        let b = [1.0, -2.0, 3.0, 0.5, 0.0];
        assert_eq!(solve_gauss_jordan(id, b, 1e-12), Some(b));
        let mut rng = Stream::new(4, 1);
        for _ in 0..50 {
            let a: [[f64; 8]; 8] =
                std::array::from_fn(|_| std::array::from_fn(|_| rng.uniform(-1.0, 1.0)));
            let b: [f64; 8] = std::array::from_fn(|_| rng.uniform(-1.0, 1.0));
            let x = solve_gauss_jordan(a, b, 1e-12).unwrap();
            assert!(residual(&a, &x, &b) < 1e-10);
        }
    }

    #[test]
    fn a_zero_leading_entry_needs_the_pivot() {
        let a = [[0.0, 1.0, 2.0], [1.0, 0.0, 0.0], [0.0, 3.0, 1.0]];
        let b = [5.0, 1.0, 4.0];
        let x = solve_gauss_jordan(a, b, 1e-12).unwrap();
        assert!(residual(&a, &x, &b) < 1e-14, "{x:?}");
        for (got, want) in x.iter().zip([1.0, 0.6, 2.2]) {
            assert!((got - want).abs() < 1e-14);
        }
    }

    #[test]
    fn rank_deficient_systems_are_refused() {
        // Third row = first + second.
        let a = [[1.0, 2.0, 3.0], [0.5, -1.0, 2.0], [1.5, 1.0, 5.0]];
        assert_eq!(solve_gauss_jordan(a, [1.0, 2.0, 3.0], 1e-12), None);
        assert_eq!(solve_gauss_jordan([[0.0; 4]; 4], [1.0; 4], 0.0), None);
        let mut nan = a;
        nan[0][0] = f64::NAN;
        assert_eq!(solve_gauss_jordan(nan, [1.0; 3], 1e-12), None);
    }

    #[test]
    fn extreme_scales_with_a_matching_pivot_floor() {
        let a = [[2.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 4.0]];
        let b = [1.0, 2.0, 3.0];
        let x1 = solve_gauss_jordan(a, b, 1e-12).unwrap();
        for scale in [1e-150, 1e150] {
            let s = a.map(|r| r.map(|v| v * scale));
            // The floor is absolute: at 1e-150 the default refuses, a
            // floor in the matrix's units solves.
            if scale < 1.0 {
                assert_eq!(solve_gauss_jordan(s, b, 1e-12), None);
            }
            let x = solve_gauss_jordan(s, b, 1e-12 * scale).unwrap();
            for k in 0..3 {
                assert!((x[k] * scale - x1[k]).abs() < 1e-14, "{scale}: {x:?}");
            }
        }
    }
}
