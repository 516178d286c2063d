//! File formats and atomic writes.

pub mod atomic;
pub mod colmap;
pub mod gaussian_ply;
pub mod image;
pub mod pickle;
pub mod pointcloud;
pub mod scan_pair;
pub mod tar_gz;
pub mod trajectory;
