//! Structure from motion building blocks.

pub mod bundle;
pub mod essential;
pub mod evaluate;
pub mod export;
pub mod features;
pub mod homography;
pub mod incremental;
pub mod matching;
pub mod p3p;
pub mod ransac;
pub mod rig;
#[cfg(test)]
mod test_support;
pub mod tracks;
pub mod triangulate;
