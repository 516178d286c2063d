//! Cholesky factorisation of a dense symmetric positive-definite matrix,
//! row-major in a slice, and the solves built on it: bundle adjustment's
//! reduced camera system (6 unknowns per free pose, up to 12,000) and its
//! 3x3 point blocks.
//!
//! Only the lower triangle is read and written. A factorisation that meets
//! a pivot that is not positive and finite reports its index instead of
//! producing NaNs, so a damped solver can raise its damping and retry.

use rayon::prelude::*;

/// `a · b` over the shorter length, in four interleaved partial sums added
/// as `(s0 + s1) + (s2 + s3) + tail`: four independent chains of additions
/// (which the compiler can vectorise) instead of one, in an order fixed by
/// the code, so the result depends only on the inputs.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 4];
    let mut ca = a.chunks_exact(4);
    let mut cb = b.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        acc[0] += x[0] * y[0];
        acc[1] += x[1] * y[1];
        acc[2] += x[2] * y[2];
        acc[3] += x[3] * y[3];
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// Unblocked in-place Cholesky of the lower triangle of a row-major n×n
/// matrix (the strict upper triangle is left as it is); `Err(pivot)` when it
/// is not numerically positive definite. For small `n`; [`cholesky`] runs
/// it on its diagonal blocks.
pub fn cholesky_unblocked(a: &mut [f64], n: usize) -> Result<(), usize> {
    for i in 0..n {
        for j in 0..=i {
            let s = a[i * n + j] - dot(&a[i * n..i * n + j], &a[j * n..j * n + j]);
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return Err(i);
                }
                a[i * n + i] = s.sqrt();
            } else {
                a[i * n + j] = s / a[j * n + j];
            }
        }
    }
    Ok(())
}

/// Blocked in-place Cholesky `A = L Lᵀ` of the lower triangle of a row-major
/// n×n matrix (the strict upper triangle is ignored and left unspecified).
/// Each entry is updated in a fixed order, so the result does not depend on
/// the thread count. `Err(pivot)` when not numerically positive definite.
pub fn cholesky(a: &mut [f64], n: usize) -> Result<(), usize> {
    const NB: usize = 64;
    const ROWS: usize = 8;
    let mut diag = Vec::with_capacity(NB * NB);
    let mut panel = Vec::new();
    let mut k0 = 0;
    while k0 < n {
        let k1 = (k0 + NB).min(n);
        let b = k1 - k0;
        diag.clear();
        for r in k0..k1 {
            diag.extend_from_slice(&a[r * n + k0..r * n + k1]);
        }
        cholesky_unblocked(&mut diag, b).map_err(|p| k0 + p)?;
        for r in 0..b {
            a[(k0 + r) * n + k0..(k0 + r) * n + k1].copy_from_slice(&diag[r * b..(r + 1) * b]);
        }
        if k1 == n {
            break;
        }
        // Panel: rows below the block, solved against L_kkᵀ.
        panel.clear();
        for r in k1..n {
            panel.extend_from_slice(&a[r * n + k0..r * n + k1]);
        }
        let l = &diag;
        panel.par_chunks_mut(b).for_each(|row| {
            for i in 0..b {
                let s = row[i] - dot(&l[i * b..i * b + i], &row[..i]);
                row[i] = s / l[i * b + i];
            }
        });
        for (r, row) in panel.chunks(b).enumerate() {
            a[(k1 + r) * n + k0..(k1 + r) * n + k1].copy_from_slice(row);
        }
        // Trailing update of the lower triangle: A_ij -= P_i · P_j.
        let pn = &panel;
        a[k1 * n..]
            .par_chunks_mut(ROWS * n)
            .enumerate()
            .for_each(|(cb, rows)| {
                let r0 = cb * ROWS;
                let nr = rows.len() / n;
                for jr in 0..r0 + nr {
                    let pj = &pn[jr * b..(jr + 1) * b];
                    for ir in jr.max(r0)..r0 + nr {
                        let pi = &pn[ir * b..(ir + 1) * b];
                        rows[(ir - r0) * n + k1 + jr] -= dot(pi, pj);
                    }
                }
            });
        k0 = k1;
    }
    Ok(())
}

/// Solve `L Lᵀ x = b` in place given the factor from [`cholesky`].
pub fn cholesky_solve(l: &[f64], n: usize, x: &mut [f64]) {
    for i in 0..n {
        let s = x[i] - dot(&l[i * n..i * n + i], &x[..i]);
        x[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        x[i] /= l[i * n + i];
        let xi = x[i];
        for k in 0..i {
            x[k] -= l[i * n + k] * xi;
        }
    }
}

/// Inverse of a symmetric positive-definite 3×3 (row-major) by Cholesky.
pub fn spd_inverse3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let mut l = *m;
    cholesky_unblocked(&mut l, 3).ok()?;
    let mut inv = [0.0; 9];
    for c in 0..3 {
        let mut e = [0.0; 3];
        e[c] = 1.0;
        cholesky_solve(&l, 3, &mut e);
        for r in 0..3 {
            inv[r * 3 + c] = e[r];
        }
    }
    inv.iter().all(|v| v.is_finite()).then_some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rng::Stream;

    /// `M Mᵀ + shift I` for a random n×n `M`.
    fn spd(n: usize, seed: u64, shift: f64) -> Vec<f64> {
        let mut rng = Stream::new(seed, 4);
        let m: Vec<f64> = (0..n * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = dot(&m[i * n..i * n + n], &m[j * n..j * n + n]);
            }
            a[i * n + i] += shift;
        }
        a
    }

    #[test]
    fn blocked_cholesky_matches_and_fails_cleanly() {
        let n = 150; // crosses two block boundaries
        let a = spd(n, 3, 1.0);
        let x_true: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..n).map(|i| dot(&a[i * n..i * n + n], &x_true)).collect();
        let mut l = a.clone();
        cholesky(&mut l, n).unwrap();
        for i in 0..n {
            for j in 0..=i {
                let s = dot(&l[i * n..i * n + j + 1], &l[j * n..j * n + j + 1]);
                assert!((s - a[i * n + j]).abs() < 1e-9 * (1.0 + a[i * n + j].abs()));
            }
        }
        let mut x = b.clone();
        cholesky_solve(&l, n, &mut x);
        for i in 0..n {
            assert!((x[i] - x_true[i]).abs() < 1e-8);
        }
        // Indefinite in the second block.
        let mut bad = a.clone();
        bad[100 * n + 100] = -1e6;
        assert_eq!(cholesky(&mut bad, n), Err(100));
        let mut nan = a;
        nan[5 * n + 2] = f64::NAN;
        assert!(cholesky(&mut nan, n).is_err());
    }

    #[test]
    fn blocked_and_unblocked_agree_bit_for_bit_on_any_thread_count() {
        // On a single block the blocked form is the unblocked one; across
        // blocks it sums in another order, but a fixed one: the thread
        // count changes nothing.
        let n = 40;
        let a = spd(n, 5, 0.5);
        let mut l1 = a.clone();
        cholesky(&mut l1, n).unwrap();
        let mut l2 = a.clone();
        cholesky_unblocked(&mut l2, n).unwrap();
        assert_eq!(l1, l2);
        let n = 200;
        let a = spd(n, 6, 0.5);
        let run = |threads: usize| {
            let mut l = a.clone();
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| cholesky(&mut l, n)).unwrap();
            l
        };
        let one = run(1);
        assert_eq!(one, run(3));
        assert_eq!(one, run(2));
    }

    #[test]
    fn identity_and_diagonal_factor_exactly() {
        let n = 70;
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            // Perfect squares: the square roots, and so the solve, are exact.
            a[i * n + i] = (((i % 7) + 1) as f64).powi(2);
        }
        let mut l = a.clone();
        cholesky(&mut l, n).unwrap();
        for i in 0..n {
            for j in 0..=i {
                let want = if i == j { a[i * n + i].sqrt() } else { 0.0 };
                assert_eq!(l[i * n + j], want);
            }
        }
        let mut x: Vec<f64> = (0..n).map(|i| a[i * n + i]).collect();
        cholesky_solve(&l, n, &mut x);
        assert!(x.iter().all(|&v| v == 1.0));
    }

    #[test]
    fn rank_deficient_input_is_refused() {
        // u uᵀ: rank 1, the second pivot is zero (or a rounding residue).
        let u = [1.0, 2.0, -1.0, 0.5];
        let mut a: Vec<f64> = (0..16).map(|k| u[k / 4] * u[k % 4]).collect();
        assert!(cholesky_unblocked(&mut a, 4).is_err());
        let mut z = vec![0.0; 9];
        assert_eq!(cholesky(&mut z, 3), Err(0));
        let rank2 = [1.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 2.0];
        assert_eq!(spd_inverse3(&rank2), None);
    }

    #[test]
    fn spd_inverse3_inverts() {
        let m = [4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0];
        let inv = spd_inverse3(&m).unwrap();
        for r in 0..3 {
            for c in 0..3 {
                let p: f64 = (0..3).map(|k| m[r * 3 + k] * inv[k * 3 + c]).sum();
                let want = if r == c { 1.0 } else { 0.0 };
                assert!((p - want).abs() < 1e-15, "{r} {c}: {p}");
            }
        }
        // Symmetric to rounding (each column is its own solve).
        for (a, b) in [(1, 3), (2, 6), (5, 7)] {
            assert!((inv[a] - inv[b]).abs() < 1e-16, "{inv:?}");
        }
    }

    #[test]
    fn extreme_scales() {
        // The factor scales with the square root; the solve is unchanged.
        let n = 80;
        let a = spd(n, 7, 1.0);
        let b: Vec<f64> = (0..n).map(|i| (i as f64).cos()).collect();
        let mut l = a.clone();
        cholesky(&mut l, n).unwrap();
        let mut x1 = b.clone();
        cholesky_solve(&l, n, &mut x1);
        for scale in [1e-150, 1e150] {
            let mut ls: Vec<f64> = a.iter().map(|v| v * scale).collect();
            cholesky(&mut ls, n).unwrap();
            for i in 0..n {
                for j in 0..=i {
                    let e = ls[i * n + j] / scale.sqrt() - l[i * n + j];
                    assert!(e.abs() < 1e-12 * (1.0 + l[i * n + j].abs()), "{scale}");
                }
            }
            let mut x: Vec<f64> = b.iter().map(|v| v * scale).collect();
            cholesky_solve(&ls, n, &mut x);
            for (xs, x1) in x.iter().zip(&x1) {
                assert!((xs - x1).abs() < 1e-10 * (1.0 + x1.abs()), "{scale}");
            }
        }
        // Overflow is a failed pivot, not a NaN factor.
        let mut huge = vec![1e300, 0.0, 0.0, 1e300];
        huge[0] = f64::INFINITY;
        assert_eq!(cholesky(&mut huge, 2), Err(0));
    }
}
