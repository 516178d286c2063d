//! One module per kernel: the host wrapper that launches `shaders/NAME.wgsl`
//! and the plain CPU reference it must match, side by side.

pub mod colorize;
pub mod colorize_cpu;
pub mod compact;
/// The kernel contract's runner and test inputs (`kernels-spec/*.toml`);
/// only with the `conformance` feature (tests and benches).
#[cfg(feature = "conformance")]
pub mod conformance;
pub mod cpu_simd;
pub mod cubemap_erp;
pub mod erp_cubemap;
pub mod erp_cubemap_cpu;
pub mod fpfh;
pub mod fpfh_match;
pub mod icp;
pub mod orb_describe;
pub mod orb_fast;
pub mod orb_match;
pub mod orb_pyramid;
pub mod orb_select;
pub mod prefix_sum;
pub mod prism;
pub mod prism_cpu;
pub mod radix_sort;
pub mod splat_adam;
pub mod splat_densify;
pub mod splat_densify_stats;
pub mod splat_depth_loss;
pub mod splat_intersect;
pub mod splat_intersect_cpu;
pub mod splat_loss;
pub mod splat_loss_cpu;
pub mod splat_project_bwd;
pub mod splat_project_cpu;
pub mod splat_project_fwd;
pub mod splat_raster_bwd;
pub mod splat_raster_cpu;
pub mod splat_raster_fwd;
pub mod voxel_grid;
pub mod wgsl;
