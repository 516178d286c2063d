//! Global registration of two clouds, as the seed paper (after Open3D's
//! pipeline) does it: thin both to one point per voxel, describe each point
//! by FPFH ([`crate::kernels::fpfh`]: normals, SPFH, the weighted sum),
//! match descriptors by nearest neighbour with the mutual filter
//! ([`crate::kernels::fpfh_match`]), and find the rigid motion most matches
//! agree on by RANSAC ([`super::ransac`]). The radii follow Open3D's
//! examples as multiples of the voxel: normals over 2 voxels, features over
//! 5, inliers within 1.5.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::ransac::{ransac, RansacParams, RansacResult};
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::kernels::fpfh::{compute_features, FpfhParams};
use crate::kernels::fpfh_match::match_features;
use crate::lidar::voxel_map::voxel_downsample;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GlobalParams {
    /// Both clouds are thinned to one point per voxel of this size (m).
    pub voxel_m: f64,
    /// Normal radius, feature radius and RANSAC inlier distance, in voxels.
    pub normal_radius_voxels: f64,
    pub feature_radius_voxels: f64,
    pub inlier_voxels: f64,
    /// Neighbour caps of the normal and feature searches (Open3D's max_nn).
    pub normal_max_nn: u32,
    pub feature_max_nn: u32,
    /// Keep a match only when each point is the other's nearest descriptor.
    pub mutual: bool,
    /// The point normals are oriented towards.
    pub viewpoint: [f64; 3],
    /// RANSAC; its inlier distance is set from `inlier_voxels`.
    pub ransac: RansacParams,
}

impl Default for GlobalParams {
    fn default() -> Self {
        GlobalParams {
            voxel_m: 0.3,
            normal_radius_voxels: 2.0,
            feature_radius_voxels: 5.0,
            inlier_voxels: 1.5,
            normal_max_nn: 30,
            feature_max_nn: 100,
            mutual: true,
            viewpoint: [0.0; 3],
            ransac: RansacParams::default(),
        }
    }
}

/// How global registration went, for `stage.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GlobalReport {
    /// Points after thinning, and those with a descriptor.
    pub source_keypoints: usize,
    pub target_keypoints: usize,
    pub source_described: usize,
    pub target_described: usize,
    pub matches: usize,
    pub ransac: RansacResult,
}

/// `T_target_source` from FPFH matches and RANSAC, with its report.
pub fn register_global(
    compute: &Compute,
    source: &[DVec3],
    target: &[DVec3],
    params: &GlobalParams,
) -> Result<(Se3, GlobalReport)> {
    if !(params.voxel_m.is_finite() && params.voxel_m > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "global registration voxel must be positive, got {}",
            params.voxel_m
        )));
    }
    let fpfh = FpfhParams {
        normal_radius: (params.normal_radius_voxels * params.voxel_m) as f32,
        normal_max_nn: params.normal_max_nn,
        feature_radius: (params.feature_radius_voxels * params.voxel_m) as f32,
        feature_max_nn: params.feature_max_nn,
        viewpoint: DVec3::from_array(params.viewpoint).as_vec3().to_array(),
    };
    let describe = |cloud: &[DVec3]| -> Result<(Vec<DVec3>, Vec<[f32; 33]>, usize)> {
        let kept = voxel_downsample(cloud, params.voxel_m);
        let points: Vec<[f32; 3]> = kept.iter().map(|p| p.as_vec3().to_array()).collect();
        let features = compute_features(compute, &points, &fpfh)?;
        let (mut pts, mut desc) = (Vec::new(), Vec::new());
        for (i, p) in kept.iter().enumerate() {
            if features.valid[i] {
                pts.push(*p);
                desc.push(features.descriptors[i]);
            }
        }
        Ok((pts, desc, kept.len()))
    };
    let (src_pts, src_desc, src_kept) = describe(source)?;
    let (tgt_pts, tgt_desc, tgt_kept) = describe(target)?;
    if src_desc.len() < 3 || tgt_desc.len() < 3 {
        return Err(Error::InvalidArgument(format!(
            "too few points with an FPFH descriptor ({} source, {} target at a {} m voxel): \
             the clouds are too sparse or too small for global registration",
            src_desc.len(),
            tgt_desc.len(),
            params.voxel_m
        )));
    }
    let matches = match_features(compute, &src_desc, &tgt_desc, params.mutual)?;
    let ransac_params = RansacParams {
        max_correspondence_m: params.inlier_voxels * params.voxel_m,
        ..params.ransac
    };
    let result = ransac(&src_pts, &tgt_pts, &matches, &ransac_params)?;
    Ok((
        result.transform,
        GlobalReport {
            source_keypoints: src_kept,
            target_keypoints: tgt_kept,
            source_described: src_desc.len(),
            target_described: tgt_desc.len(),
            matches: matches.len(),
            ransac: result,
        },
    ))
}
