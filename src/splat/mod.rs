//! 3D Gaussian Splatting: the camera and parameter layouts every kernel
//! shares ([`types`]) and their device-resident form ([`device`]), the
//! model file ([`model`]) and the dataset the trainer reads ([`dataset`]).
//! The kernels themselves live in `crate::kernels` (`splat_*`), each
//! beside its CPU reference.

pub mod dataset;
pub mod device;
pub mod model;
pub mod types;

pub use dataset::{Dataset, Split, View};
pub use device::DeviceGaussians;
pub use model::Model;
pub use types::{Camera, Gaussians, RasterOutput, Splat2d, Splat2dGrad};
