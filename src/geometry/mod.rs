//! Camera models and frames (see `../shared/CONVENTIONS.md`).

pub mod cubemap;
pub mod erp;
pub mod kdtree;
pub mod nearest;
pub mod pose;
pub mod similarity;
