//! `omnisplat view RUN_DIR|PLY`: the trained splat in a browser.
//!
//! A page bundled into the binary ([`assets`]; built from `web/` with
//! Spark, a three.js Gaussian-splat renderer that reads the 3DGS PLY as
//! `train` writes it) renders the splat with orbit and fly controls, and
//! switches the init clouds, the camera frusta and the LiDAR trajectory
//! on and off. A small `std::net` HTTP/1.1 server ([`server`], [`http`])
//! serves the page, the files named on the command line (or found in the
//! run folder) and a scene description derived from them ([`scene`]),
//! nothing else ([`site`]: an allow-list of exact URLs).

pub mod assets;
pub mod http;
pub mod scene;
pub mod server;
pub mod site;

pub use server::{host_warning, Port, Report, ServeOptions, Server, DEFAULT_PORT};
pub use site::Site;
