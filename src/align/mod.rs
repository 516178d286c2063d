//! Bringing SfM (scale-free, its own frame) and the LiDAR map (metric,
//! the world) into one frame: the similarity from the two trajectories
//! (`trajectory`), the initial guess that cloud registration (FPFH +
//! RANSAC, then ICP) refines, and the gate that decides which estimate
//! fusion may trust (`gate`).

pub mod gate;
pub mod global;
pub mod metrics;
pub mod ransac;
pub mod refine;
pub mod register;
pub mod source;
pub mod trajectory;

pub use gate::{read_alignment, Alignment, Decision, GateParams};
pub use ransac::{ransac, RansacParams, RansacResult};
pub use trajectory::{align_trajectories, TrajectoryAlignParams, TrajectoryAlignment};
