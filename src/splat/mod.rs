//! 3D Gaussian Splatting: the camera and parameter layouts every kernel
//! shares ([`types`]) and their device-resident form ([`device`]). The
//! kernels themselves live in `crate::kernels` (`splat_*`), each beside
//! its CPU reference.

pub mod device;
pub mod metrics;
pub mod optim;
pub mod types;

pub use device::DeviceGaussians;
pub use types::{Camera, Gaussians, RasterOutput, Splat2d, Splat2dGrad};
