//! Structure from motion building blocks.

pub mod bundle;
pub mod essential;
pub mod features;
pub mod homography;
pub mod p3p;
pub mod ransac;
pub mod triangulate;
