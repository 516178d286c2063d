//! The local map: a voxel hash map holding at most `max_points` points per
//! voxel (the KISS-ICP map), so the map's density stays bounded however long
//! the rig stands still. Iteration order is made deterministic by sorting
//! voxel keys, so the same input gives the same map bytes.

use std::collections::HashMap;

use glam::DVec3;

pub type VoxelKey = (i32, i32, i32);

pub fn voxel_key(p: DVec3, voxel: f64) -> VoxelKey {
    (
        (p.x / voxel).floor() as i32,
        (p.y / voxel).floor() as i32,
        (p.z / voxel).floor() as i32,
    )
}

/// Keep the first point (in input order) of every voxel.
pub fn voxel_downsample(points: &[DVec3], voxel: f64) -> Vec<DVec3> {
    let mut seen = std::collections::HashSet::with_capacity(points.len());
    points
        .iter()
        .copied()
        .filter(|&p| seen.insert(voxel_key(p, voxel)))
        .collect()
}

pub struct VoxelMap {
    pub voxel: f64,
    pub max_points: usize,
    cells: HashMap<VoxelKey, Vec<DVec3>>,
}

impl VoxelMap {
    pub fn new(voxel: f64, max_points: usize) -> Self {
        VoxelMap {
            voxel,
            max_points,
            cells: HashMap::new(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    pub fn add(&mut self, points: &[DVec3]) {
        for &p in points {
            let cell = self.cells.entry(voxel_key(p, self.voxel)).or_default();
            if cell.len() < self.max_points {
                cell.push(p);
            }
        }
    }

    /// Drop voxels farther than `distance` from `centre` (the sensor).
    pub fn remove_far(&mut self, centre: DVec3, distance: f64) {
        let d2 = distance * distance;
        self.cells.retain(|_, pts| {
            pts.first()
                .is_some_and(|p| (*p - centre).length_squared() <= d2)
        });
    }

    /// All points with, where their voxel is planar, the plane's unit normal
    /// (from the voxel's covariance: the smallest eigenvalue well below the
    /// middle one). Same order as [`VoxelMap::points`].
    pub fn points_with_normals(&self) -> (Vec<DVec3>, Vec<Option<DVec3>>) {
        let mut keys: Vec<&VoxelKey> = self.cells.keys().collect();
        keys.sort();
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for k in keys {
            let cell = &self.cells[k];
            let normal = plane_normal(cell);
            for &p in cell {
                points.push(p);
                normals.push(normal);
            }
        }
        (points, normals)
    }

    /// All points, in sorted voxel order.
    pub fn points(&self) -> Vec<DVec3> {
        let mut keys: Vec<&VoxelKey> = self.cells.keys().collect();
        keys.sort();
        keys.into_iter()
            .flat_map(|k| self.cells[k].iter().copied())
            .collect()
    }
}

impl VoxelMap {
    /// The plane normal of `p`'s voxel, if it is planar (see
    /// [`super::localizability`]).
    pub fn plane_normal_at(&self, p: DVec3) -> Option<DVec3> {
        plane_normal(self.cells.get(&voxel_key(p, self.voxel))?)
    }
}

/// Fewer points than this in a voxel give no plane (nor direction).
const MIN_PLANE_POINTS: usize = 6;

/// The (unnormalised) covariance of `pts` about their mean.
fn covariance(pts: &[DVec3]) -> [[f64; 3]; 3] {
    let mean = pts.iter().copied().sum::<DVec3>() / pts.len() as f64;
    let mut c = [[0.0f64; 3]; 3];
    for p in pts {
        let d = *p - mean;
        let d = [d.x, d.y, d.z];
        for i in 0..3 {
            for j in 0..3 {
                c[i][j] += d[i] * d[j];
            }
        }
    }
    c
}

/// Normal of the best-fit plane of `pts`, if they are many and flat enough.
pub fn plane_normal(pts: &[DVec3]) -> Option<DVec3> {
    if pts.len() < MIN_PLANE_POINTS {
        return None;
    }
    let (values, vectors) = super::linalg::symmetric_eigen(&covariance(pts));
    if values[0] > 0.05 * values[1] || values[1] <= 1e-12 {
        return None;
    }
    Some(DVec3::new(vectors[0][0], vectors[1][0], vectors[2][0]).normalize())
}
