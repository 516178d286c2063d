//! A keyframe as SfM sees it: one rigid rig of six 90° cube faces sharing a
//! centre, and the ORB features of all six faces as unit bearings in the
//! panorama (rig) frame.
//!
//! Working on bearings is what makes the rig a single camera: a feature
//! that moves from face F to face R while the vehicle turns is still one
//! bearing in one frame, matching and geometry never need to know which face
//! it came from, and only the bundle adjustment (whose residuals are face
//! pixels) looks the face up again.

use glam::{DMat3, DVec2, DVec3};

use crate::error::Result;
use crate::geometry::cubemap::{Face, FaceIntrinsics};
use crate::gpu::Compute;
use crate::io::image::{unpack, PackedImage};
use crate::kernels::orb_describe::Descriptor;
use crate::sfm::features::{extract, gray, OrbParams};

/// The features of one keyframe, all six faces concatenated (face F's
/// first, then R B L U D, each in the extractor's order).
#[derive(Debug, Clone, Default)]
pub struct RigFeatures {
    /// Unit bearing in the panorama frame.
    pub bearings: Vec<DVec3>,
    /// Face index (`Face::ALL` order).
    pub face: Vec<u8>,
    /// Pixel-index coordinates on that face (integer = pixel centre).
    pub pixel: Vec<DVec2>,
    pub descriptors: Vec<Descriptor>,
    pub colour: Vec<[u8; 3]>,
    /// Keypoints detected per face.
    pub per_face: [usize; 6],
}

impl RigFeatures {
    pub fn len(&self) -> usize {
        self.bearings.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bearings.is_empty()
    }
}

/// `R_face_pano` for each face: the constant rotations that hold the rig rigid.
pub fn face_from_rig() -> [DMat3; 6] {
    Face::ALL.map(|f| f.rotation_pano_face().transpose())
}

/// Normalised face coordinates (x/z, y/z) of a face pixel.
pub fn normalised(k: &FaceIntrinsics, pixel: DVec2) -> DVec2 {
    let r = k.ray(pixel.x, pixel.y);
    DVec2::new(r.x, r.y)
}

/// ORB on each face (GPU or CPU as `compute` says), lifted to bearings.
pub fn extract_rig(
    compute: &Compute,
    faces: &[PackedImage; 6],
    params: &OrbParams,
) -> Result<RigFeatures> {
    let mut out = RigFeatures::default();
    for (fi, (face, img)) in Face::ALL.iter().zip(faces).enumerate() {
        let k = FaceIntrinsics::new(img.width);
        let r_pano_face = face.rotation_pano_face();
        let g = gray(img);
        let features = extract(compute, &g, img.width, img.height, params)?;
        out.per_face[fi] = features.keypoints.len();
        for (kp, d) in features.keypoints.iter().zip(features.descriptors) {
            let pixel = DVec2::new(kp.x as f64, kp.y as f64);
            out.bearings
                .push((r_pano_face * k.ray(pixel.x, pixel.y)).normalize());
            out.face.push(fi as u8);
            out.pixel.push(pixel);
            out.descriptors.push(d);
            let (x, y) = (
                (kp.x.round() as u32).min(img.width - 1),
                (kp.y.round() as u32).min(img.height - 1),
            );
            let p = unpack(img.pixels[(y * img.width + x) as usize]);
            out.colour.push([p[0], p[1], p[2]]);
        }
    }
    Ok(out)
}
