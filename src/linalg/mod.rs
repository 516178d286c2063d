//! Dense linear algebra for the small, fixed-size systems of the geometry
//! solvers, and the one dense factorisation bundle adjustment needs.
//!
//! The solvers work on 3x3 to 9x9 matrices (Kabsch and essential-matrix
//! SVDs, ICP and RANSAC-refinement normal equations, Horn's 4x4 quaternion
//! matrix, the 8x8 homography system), plus bundle adjustment's reduced
//! camera system (dense, up to 12,000 unknowns). They used to carry their
//! own copies; this module is the one home, split by concern:
//!
//! * [`eigen`]: the symmetric eigen decomposition (cyclic Jacobi) and the
//!   least-squares solve in its basis that leaves unconstrained directions
//!   at zero (ICP degeneracy, LM gauge freedoms, triangulation).
//! * [`svd`]: the 3x3 SVD with proper rotations, and the Kabsch rotation
//!   from a correlation matrix built on it.
//! * [`gauss`]: Gauss-Jordan elimination with partial pivoting for a square
//!   system that is not symmetric.
//! * [`cholesky`](mod@cholesky): the blocked, thread-count-independent
//!   Cholesky of a row-major n x n matrix, its solve, and the 3x3 SPD
//!   inverse.
//!
//! Our own code rather than nalgebra or faer: the sizes are tiny and known at
//! compile time (const-generic arrays, no allocation), and each routine's
//! operation order is fixed, which the bit-identical artifacts rely on; a
//! library's kernels may change their blocking or summation order between
//! versions or with the CPU's vector width.

pub mod cholesky;
pub mod eigen;
pub mod gauss;
pub mod svd;

pub use cholesky::{cholesky, cholesky_solve, cholesky_unblocked, spd_inverse3};
pub use eigen::{solve_well_conditioned, symmetric_eigen, EigenSolve};
pub use gauss::solve_gauss_jordan;
pub use svd::{rotation_from_correlation, svd3};

/// The normal equations of a 6-DoF (SE(3)) Gauss-Newton step.
pub type Mat6 = [[f64; 6]; 6];
pub type Vec6 = [f64; 6];
