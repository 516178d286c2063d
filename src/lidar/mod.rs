//! The LiDAR branch: KISS-ICP-style odometry over a log's sweeps, building a
//! metric map. The neighbour search is `kernels::voxel_grid` (GPU) or its
//! k-d tree reference (CPU), through `NeighbourIndex`.

pub mod dense_map;
pub mod icp;
pub mod localizability;
pub mod odometry;
pub mod outliers;
pub mod voxel_map;
