//! A trained (or initial) model: [`Gaussians`] with its SH degree, read
//! from and written to the original 3DGS PLY layout
//! ([`crate::io::gaussian_ply`]), and built from a coloured point cloud as
//! the original's `create_from_pcd` does.
//!
//! The file keeps SH coefficients channel-major (`f_rest` = all red, then
//! green, then blue); the kernels read them coefficient-major, three
//! channels together (one 12-byte load per coefficient). The conversion is
//! here and only here.

use std::path::Path;

use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::gaussian_ply::{
    read_gaussian_ply, rest_per_channel, write_gaussian_ply, GaussianCloud,
};

use super::types::{Gaussians, MAX_SH_DEGREE, SH_REST};

/// Gaussians with the SH degree they carry (and are written with).
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub sh_degree: u32,
    pub gaussians: Gaussians,
}

impl Model {
    /// From a file cloud of any degree ≤ 3; coefficients above its degree
    /// start at zero.
    pub fn from_cloud(cloud: &GaussianCloud) -> Result<Model> {
        cloud
            .validate()
            .map_err(|e| Error::InvalidArgument(format!("Gaussian cloud: {e}")))?;
        if cloud.sh_degree > MAX_SH_DEGREE {
            return Err(Error::InvalidArgument(format!(
                "SH degree {} is above {MAX_SH_DEGREE}",
                cloud.sh_degree
            )));
        }
        let n = cloud.len();
        let per = rest_per_channel(cloud.sh_degree);
        let mut sh_rest = vec![0.0f32; n * SH_REST];
        for i in 0..n {
            let file = cloud.sh_rest_of(i);
            for c in 0..3 {
                for k in 0..per {
                    sh_rest[i * SH_REST + 3 * k + c] = file[c * per + k];
                }
            }
        }
        Ok(Model {
            sh_degree: cloud.sh_degree,
            gaussians: Gaussians {
                means: cloud.means.clone(),
                log_scales: cloud.log_scale.clone(),
                quats: cloud.rotation_wxyz.clone(),
                opacity_logits: cloud.opacity_logit.clone(),
                sh_dc: cloud.sh_dc.clone(),
                sh_rest,
            },
        })
    }

    /// The file cloud at this model's degree (higher coefficients dropped).
    pub fn to_cloud(&self) -> GaussianCloud {
        let g = &self.gaussians;
        let n = g.len();
        let per = rest_per_channel(self.sh_degree);
        let mut sh_rest = vec![0.0f32; n * 3 * per];
        for i in 0..n {
            for c in 0..3 {
                for k in 0..per {
                    sh_rest[i * 3 * per + c * per + k] = g.sh_rest[i * SH_REST + 3 * k + c];
                }
            }
        }
        GaussianCloud {
            sh_degree: self.sh_degree,
            means: g.means.clone(),
            normals: vec![[0.0; 3]; n],
            sh_dc: g.sh_dc.clone(),
            sh_rest,
            opacity_logit: g.opacity_logits.clone(),
            log_scale: g.log_scales.clone(),
            rotation_wxyz: g.quats.clone(),
        }
    }

    /// The original's initialisation from coloured points, at `sh_degree`.
    pub fn from_points(
        compute: &Compute,
        points: &[[f32; 3]],
        rgb: &[[u8; 3]],
        sh_degree: u32,
    ) -> Result<Model> {
        let cloud = GaussianCloud::from_coloured_points(compute, points, rgb, sh_degree)?;
        Model::from_cloud(&cloud)
    }

    pub fn read(path: &Path) -> Result<Model> {
        let cloud = read_gaussian_ply(path)?;
        Model::from_cloud(&cloud).map_err(|e| Error::bad_file(path, e.to_string()))
    }

    /// Atomic write in the 3DGS layout; returns the bytes written.
    pub fn write(&self, path: &Path) -> Result<u64> {
        write_gaussian_ply(path, &self.to_cloud())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(degree: u32) -> GaussianCloud {
        let n = 3;
        let per = rest_per_channel(degree);
        GaussianCloud {
            sh_degree: degree,
            means: (0..n).map(|i| [i as f32, 1.0, 2.0]).collect(),
            normals: vec![[0.0; 3]; n],
            sh_dc: vec![[0.1, 0.2, 0.3]; n],
            sh_rest: (0..n * 3 * per).map(|i| i as f32).collect(),
            opacity_logit: vec![-2.0; n],
            log_scale: vec![[-1.0, -2.0, -3.0]; n],
            rotation_wxyz: vec![[1.0, 0.0, 0.0, 0.0]; n],
        }
    }

    #[test]
    fn file_layout_round_trips_at_every_degree() {
        for degree in 0..=3 {
            let c = cloud(degree);
            let m = Model::from_cloud(&c).unwrap();
            assert_eq!(m.to_cloud(), c, "degree {degree}");
        }
    }

    #[test]
    fn channel_major_file_becomes_coefficient_major() {
        let c = cloud(1);
        let m = Model::from_cloud(&c).unwrap();
        // Degree 1: 3 per channel; file value c * 3 + k of Gaussian 0 is
        // coefficient k + 1 of channel c.
        for ch in 0..3 {
            for k in 0..3 {
                assert_eq!(m.gaussians.sh_rest[3 * k + ch], (ch * 3 + k) as f32);
            }
        }
        // Coefficients above the file's degree are zero.
        assert!(m.gaussians.sh_rest[9..SH_REST].iter().all(|&v| v == 0.0));
    }
}
