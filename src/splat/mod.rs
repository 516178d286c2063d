//! 3D Gaussian Splatting: the camera and parameter layouts every kernel
//! shares ([`types`]). The kernels themselves live in `crate::kernels`
//! (`splat_*`), each beside its CPU reference.

pub mod types;

pub use types::{Camera, Gaussians, RasterOutput, Splat2d, Splat2dGrad};
