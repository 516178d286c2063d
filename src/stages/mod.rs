//! Pipeline stages, one module each, callable from the library, from their
//! own subcommand, or from `demo`.

pub mod colorize;
pub mod cubemap;
pub mod demo;
pub mod ingest;
pub mod keyframes;
pub mod lidar_map;
pub mod prism;
pub mod sfm;
