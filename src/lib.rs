//! omnisplat: archived omnidirectional RGB + LiDAR logs to 3D Gaussian
//! Splatting digital twins. Heavy stages are WGSL compute kernels
//! (`shaders/`, specified in `kernels-spec/`) launched by thin hosts in
//! [`kernels`], each beside the CPU reference it is checked against.

pub mod align;
pub mod artifacts;
pub mod error;
pub mod geometry;
pub mod gpu;
pub mod io;
pub mod kernels;
pub mod lidar;
pub mod linalg;
pub mod log;
pub mod pipeline;
pub mod progress;
pub mod report;
pub mod sfm;
pub mod splat;
pub mod stages;
pub mod synth;
pub mod viewer;

pub use error::{Error, Result};
