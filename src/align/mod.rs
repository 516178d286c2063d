//! Bringing SfM (scale-free, its own frame) and the LiDAR map (metric,
//! the world) into one frame. First piece: the similarity from the two
//! trajectories (`trajectory`), the initial guess that cloud registration
//! (FPFH + RANSAC, then ICP) refines.

pub mod trajectory;

pub use trajectory::{align_trajectories, TrajectoryAlignParams, TrajectoryAlignment};
