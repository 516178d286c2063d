//! The f64 math the projection's CPU references share with each other and
//! with the tests: quaternion to rotation (and its derivative), the real
//! spherical-harmonic basis (and its derivative), small 3x3 helpers. The
//! WGSL kernels carry their own f32 copies; these are the statement they
//! are checked against, kept in one place so the forward reference, the
//! backward reference and the finite-difference tests cannot drift apart.

/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// SH band 0 constant, `1 / (2 sqrt(pi))`.
pub const SH_C0: f64 = 0.282_094_791_773_878_14;
/// SH band 1 constant, `sqrt(3) / (2 sqrt(pi))`.
pub const SH_C1: f64 = 0.488_602_511_902_919_9;
/// SH band 2 constants (the original 3DGS / gsplat signs).
pub const SH_C2: [f64; 5] = [
    1.092_548_430_592_079_2,
    -1.092_548_430_592_079_2,
    0.315_391_565_252_520_05,
    -1.092_548_430_592_079_2,
    0.546_274_215_296_039_6,
];
/// SH band 3 constants (the original 3DGS / gsplat signs).
pub const SH_C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

pub fn to_f64<const N: usize>(v: [f32; N]) -> [f64; N] {
    v.map(|x| x as f64)
}

pub fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, cij) in row.iter_mut().enumerate() {
            *cij = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

pub fn transpose(a: &Mat3) -> Mat3 {
    let mut t = [[0.0; 3]; 3];
    for (i, row) in a.iter().enumerate() {
        for (j, &x) in row.iter().enumerate() {
            t[j][i] = x;
        }
    }
    t
}

pub fn mat_vec(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [dot3(a[0], v), dot3(a[1], v), dot3(a[2], v)]
}

/// Rotation of a unit quaternion `w x y z`.
pub fn quat_to_rotation(q: [f64; 4]) -> Mat3 {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The gradient with respect to a unit quaternion `w x y z` of a loss
/// whose gradient with respect to [`quat_to_rotation`]'s matrix is `g`
/// (the formula differentiated as written, before any normalisation).
pub fn quat_to_rotation_backward(q: [f64; 4], g: &Mat3) -> [f64; 4] {
    let [w, x, y, z] = q;
    let gw =
        2.0 * (-z * g[0][1] + y * g[0][2] + z * g[1][0] - x * g[1][2] - y * g[2][0] + x * g[2][1]);
    let gx = 2.0
        * (y * g[0][1] + z * g[0][2] + y * g[1][0] - 2.0 * x * g[1][1] - w * g[1][2]
            + z * g[2][0]
            + w * g[2][1]
            - 2.0 * x * g[2][2]);
    let gy = 2.0
        * (-2.0 * y * g[0][0] + x * g[0][1] + w * g[0][2] + x * g[1][0] + z * g[1][2]
            - w * g[2][0]
            + z * g[2][1]
            - 2.0 * y * g[2][2]);
    let gz = 2.0
        * (-2.0 * z * g[0][0] - w * g[0][1] + x * g[0][2] + w * g[1][0] - 2.0 * z * g[1][1]
            + y * g[1][2]
            + x * g[2][0]
            + y * g[2][1]);
    [gw, gx, gy, gz]
}

/// `q / |q|` and `|q|`; a zero quaternion gives `None` (no rotation).
pub fn normalize_quat(q: [f64; 4]) -> Option<([f64; 4], f64)> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    (n > 0.0 && n.is_finite()).then(|| (q.map(|c| c / n), n))
}

/// Through `q ↦ q / |q|`: the gradient with respect to the unnormalised
/// quaternion from the one with respect to the unit quaternion `qn`
/// (`(I - qn qnᵀ) g / |q|`, orthogonal to `q`: scaling `q` changes nothing).
pub fn normalize_quat_backward(qn: [f64; 4], norm: f64, g: [f64; 4]) -> [f64; 4] {
    let along: f64 = (0..4).map(|i| qn[i] * g[i]).sum();
    std::array::from_fn(|i| (g[i] - along * qn[i]) / norm)
}

/// The real SH basis at the unit direction `d`, coefficients `0..(degree+1)²`
/// in the original's order (the rest are zero).
pub fn sh_basis(degree: u32, d: [f64; 3]) -> [f64; 16] {
    let [x, y, z] = d;
    let mut b = [0.0; 16];
    b[0] = SH_C0;
    if degree >= 1 {
        b[1] = -SH_C1 * y;
        b[2] = SH_C1 * z;
        b[3] = -SH_C1 * x;
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[4] = SH_C2[0] * x * y;
        b[5] = SH_C2[1] * y * z;
        b[6] = SH_C2[2] * (2.0 * zz - xx - yy);
        b[7] = SH_C2[3] * x * z;
        b[8] = SH_C2[4] * (xx - yy);
    }
    if degree >= 3 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[9] = SH_C3[0] * y * (3.0 * xx - yy);
        b[10] = SH_C3[1] * x * y * z;
        b[11] = SH_C3[2] * y * (4.0 * zz - xx - yy);
        b[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
        b[13] = SH_C3[4] * x * (4.0 * zz - xx - yy);
        b[14] = SH_C3[5] * z * (xx - yy);
        b[15] = SH_C3[6] * x * (xx - 3.0 * yy);
    }
    b
}

/// The partial derivatives of each [`sh_basis`] polynomial with respect to
/// `x, y, z`, taken as independent variables (the caller chains them
/// through the normalisation of the direction).
pub fn sh_basis_gradient(degree: u32, d: [f64; 3]) -> [[f64; 3]; 16] {
    let [x, y, z] = d;
    let mut g = [[0.0; 3]; 16];
    if degree >= 1 {
        g[1] = [0.0, -SH_C1, 0.0];
        g[2] = [0.0, 0.0, SH_C1];
        g[3] = [-SH_C1, 0.0, 0.0];
    }
    if degree >= 2 {
        g[4] = [SH_C2[0] * y, SH_C2[0] * x, 0.0];
        g[5] = [0.0, SH_C2[1] * z, SH_C2[1] * y];
        g[6] = [-2.0 * SH_C2[2] * x, -2.0 * SH_C2[2] * y, 4.0 * SH_C2[2] * z];
        g[7] = [SH_C2[3] * z, 0.0, SH_C2[3] * x];
        g[8] = [2.0 * SH_C2[4] * x, -2.0 * SH_C2[4] * y, 0.0];
    }
    if degree >= 3 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        g[9] = [
            SH_C3[0] * 6.0 * x * y,
            SH_C3[0] * (3.0 * xx - 3.0 * yy),
            0.0,
        ];
        g[10] = [SH_C3[1] * y * z, SH_C3[1] * x * z, SH_C3[1] * x * y];
        g[11] = [
            SH_C3[2] * -2.0 * x * y,
            SH_C3[2] * (4.0 * zz - xx - 3.0 * yy),
            SH_C3[2] * 8.0 * y * z,
        ];
        g[12] = [
            SH_C3[3] * -6.0 * x * z,
            SH_C3[3] * -6.0 * y * z,
            SH_C3[3] * (6.0 * zz - 3.0 * xx - 3.0 * yy),
        ];
        g[13] = [
            SH_C3[4] * (4.0 * zz - 3.0 * xx - yy),
            SH_C3[4] * -2.0 * x * y,
            SH_C3[4] * 8.0 * x * z,
        ];
        g[14] = [
            SH_C3[5] * 2.0 * x * z,
            SH_C3[5] * -2.0 * y * z,
            SH_C3[5] * (xx - yy),
        ];
        g[15] = [
            SH_C3[6] * (3.0 * xx - 3.0 * yy),
            SH_C3[6] * -6.0 * x * y,
            0.0,
        ];
    }
    g
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-component checks read best indexed
mod tests {
    use super::*;

    #[test]
    fn rotation_is_orthonormal_and_its_backward_matches_finite_differences() {
        let q = normalize_quat([0.3, -0.5, 0.7, 0.2]).unwrap().0;
        let r = quat_to_rotation(q);
        let rrt = mat_mul(&r, &transpose(&r));
        for (i, row) in rrt.iter().enumerate() {
            for (j, &x) in row.iter().enumerate() {
                assert!((x - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        // A fixed linear loss sum(g ∘ R(q)), differentiated in q as written.
        let g = [[0.3, -1.2, 0.5], [0.8, 0.1, -0.7], [-0.4, 0.9, 0.6]];
        let loss = |q: [f64; 4]| -> f64 {
            let r = quat_to_rotation(q);
            (0..3)
                .flat_map(|i| (0..3).map(move |j| (i, j)))
                .map(|(i, j)| g[i][j] * r[i][j])
                .sum()
        };
        let got = quat_to_rotation_backward(q, &g);
        for k in 0..4 {
            let (mut a, mut b) = (q, q);
            a[k] += 1e-6;
            b[k] -= 1e-6;
            let fd = (loss(a) - loss(b)) / 2e-6;
            assert!(
                (fd - got[k]).abs() < 1e-7,
                "component {k}: {fd} vs {}",
                got[k]
            );
        }
    }

    #[test]
    fn sh_gradient_matches_finite_differences() {
        let d = [0.3, -0.6, 0.74];
        let g = sh_basis_gradient(3, d);
        for k in 0..16 {
            for a in 0..3 {
                let (mut p, mut m) = (d, d);
                p[a] += 1e-6;
                m[a] -= 1e-6;
                let fd = (sh_basis(3, p)[k] - sh_basis(3, m)[k]) / 2e-6;
                assert!(
                    (fd - g[k][a]).abs() < 1e-7,
                    "basis {k} axis {a}: {fd} vs {}",
                    g[k][a]
                );
            }
        }
        // Coefficients above the degree are neither produced nor differentiated.
        assert!(sh_basis(1, d)[4..].iter().all(|&b| b == 0.0));
        assert!(sh_basis_gradient(2, d)[9..].iter().all(|g| *g == [0.0; 3]));
    }
}
