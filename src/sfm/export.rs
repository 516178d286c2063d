//! A rig reconstruction as a COLMAP sparse model: one PINHOLE camera for
//! the face size, one image per face of every registered keyframe, named as
//! the face files (`<frame>_<F|R|B|L|U|D>.png`), whose `cam_from_world` is
//! `R_face_pano · rig_from_world`, so the six images of a keyframe share one
//! centre exactly. Every feature of a face is a 2-D point (COLMAP pixel
//! coordinates: pixel centres at +0.5), carrying its 3-D point's id when it
//! is one of that point's observations.

use std::collections::BTreeMap;

use crate::geometry::cubemap::{Face, FaceIntrinsics};
use crate::geometry::pose::Se3;
use crate::io::colmap::{Camera, CameraModel, Image, Model, Point3D};
use crate::sfm::incremental::Reconstruction;
use crate::sfm::rig::RigFeatures;

pub const CAMERA_ID: u32 = 1;

/// COLMAP image id of face `face` (0..6) of keyframe `k`.
pub fn image_id(k: usize, face: usize) -> u32 {
    (k * 6 + face + 1) as u32
}

/// `frames[k]` names keyframe k's face files.
pub fn to_colmap(
    rec: &Reconstruction,
    features: &[RigFeatures],
    frames: &[String],
    face_size: u32,
) -> Model {
    let k = FaceIntrinsics::new(face_size);
    let mut model = Model::default();
    model.cameras.insert(
        CAMERA_ID,
        Camera {
            id: CAMERA_ID,
            model: CameraModel::Pinhole,
            width: face_size as u64,
            height: face_size as u64,
            params: vec![k.f, k.f, k.cx, k.cy],
        },
    );
    // Where each feature lands: (image id, index in that image's points2d).
    let mut slot: Vec<Vec<(u32, u32)>> = Vec::with_capacity(features.len());
    for (kf, feat) in features.iter().enumerate() {
        let mut per_face = [0u32; 6];
        slot.push(
            feat.face
                .iter()
                .map(|&f| {
                    let s = (image_id(kf, f as usize), per_face[f as usize]);
                    per_face[f as usize] += 1;
                    s
                })
                .collect(),
        );
        let Some(rig_from_world) = rec.poses[kf] else {
            continue;
        };
        for (fi, face) in Face::ALL.iter().enumerate() {
            let face_from_rig =
                Se3::from_mat3(face.rotation_pano_face().transpose(), glam::DVec3::ZERO);
            let points2d = feat
                .face
                .iter()
                .zip(&feat.pixel)
                .filter(|(&f, _)| f as usize == fi)
                .map(|(_, p)| (p.x + 0.5, p.y + 0.5, None))
                .collect();
            model.images.insert(
                image_id(kf, fi),
                Image {
                    id: image_id(kf, fi),
                    camera_id: CAMERA_ID,
                    name: format!("{}_{}.png", frames[kf], face.letter()),
                    cam_from_world: face_from_rig * rig_from_world,
                    points2d,
                },
            );
        }
    }
    let mut points = BTreeMap::new();
    for (i, p) in rec.points.iter().enumerate() {
        let id = i as u64 + 1;
        let mut track = Vec::with_capacity(p.observations.len());
        let mut rgb = [0u32; 3];
        for &(kf, f) in &p.observations {
            let (img, idx) = slot[kf as usize][f as usize];
            track.push((img, idx));
            let c = features[kf as usize].colour[f as usize];
            for ch in 0..3 {
                rgb[ch] += c[ch] as u32;
            }
            if let Some(image) = model.images.get_mut(&img) {
                image.points2d[idx as usize].2 = Some(id);
            }
        }
        let n = p.observations.len().max(1) as u32;
        points.insert(
            id,
            Point3D {
                id,
                xyz: p.xyz,
                rgb: rgb.map(|c| ((c + n / 2) / n) as u8),
                error: p.error_px,
                track,
            },
        );
    }
    model.points = points;
    model
}
