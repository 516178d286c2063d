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

/// A cheap multiply-rotate hash (rustc's Fx) for voxel keys: the map and
/// its searches hash millions of keys per sweep, and SipHash's resistance
/// to chosen keys buys nothing here. Iteration order never reaches an
/// output (keys are sorted first).
#[derive(Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl std::hash::Hasher for KeyHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }

    fn write_i32(&mut self, i: i32) {
        self.write_u64(i as u32 as u64);
    }

    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

pub type KeyMap<V> = HashMap<VoxelKey, V, std::hash::BuildHasherDefault<KeyHasher>>;

/// A voxel's points and, while they and their neighbours' are unchanged,
/// their plane normal (see [`VoxelMap::add`]).
#[derive(Default)]
struct Cell {
    points: Vec<DVec3>,
    normal: Option<DVec3>,
}

pub struct VoxelMap {
    pub voxel: f64,
    pub max_points: usize,
    cells: KeyMap<Cell>,
}

impl VoxelMap {
    pub fn new(voxel: f64, max_points: usize) -> Self {
        VoxelMap {
            voxel,
            max_points,
            cells: KeyMap::default(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Add points (each to its voxel, while it has room); the plane normal
    /// of every voxel that changed, and of its 26 neighbours, is computed
    /// again, the others keep theirs. A voxel whose own points give no plane
    /// takes the plane of its 3×3×3 neighbourhood's points when that is
    /// planar: far from the sensor a ground voxel holds a piece of a single
    /// scan ring (too few points, or a line), and without a normal its
    /// point-to-point residuals pull the next sweep's rings onto the map's,
    /// which the ICP can best do by pitching (a pitch δ moves a ground ring
    /// at range r by r²δ/h), the pitch bias of issue 11.
    pub fn add(&mut self, points: &[DVec3]) {
        let mut touched = Vec::new();
        for &p in points {
            let key = voxel_key(p, self.voxel);
            let cell = self.cells.entry(key).or_default();
            if cell.points.len() < self.max_points {
                cell.points.push(p);
                touched.push(key);
            }
        }
        touched.sort_unstable();
        touched.dedup();
        // A voxel too sparse or too thin for a plane of its own (on the
        // ground far from the sensor it holds a piece of one scan ring)
        // takes the plane of its neighbourhood, so a neighbour's change
        // can change its normal too.
        let mut affected: Vec<VoxelKey> = Vec::with_capacity(touched.len() * 27);
        for &(x, y, z) in &touched {
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        affected.push((x + dx, y + dy, z + dz));
                    }
                }
            }
        }
        affected.sort_unstable();
        affected.dedup();
        let mut normals = Vec::with_capacity(affected.len());
        for &key in &affected {
            let Some(cell) = self.cells.get(&key) else {
                continue;
            };
            let own = plane_normal(&cell.points);
            let normal = own.or_else(|| {
                let mut near = Vec::new();
                let (x, y, z) = key;
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            if let Some(c) = self.cells.get(&(x + dx, y + dy, z + dz)) {
                                near.extend_from_slice(&c.points);
                            }
                        }
                    }
                }
                plane_normal(&near)
            });
            normals.push((key, normal));
        }
        for (key, normal) in normals {
            if let Some(cell) = self.cells.get_mut(&key) {
                cell.normal = normal;
            }
        }
    }

    /// Drop voxels farther than `distance` from `centre` (the sensor).
    pub fn remove_far(&mut self, centre: DVec3, distance: f64) {
        let d2 = distance * distance;
        self.cells.retain(|_, cell| {
            cell.points
                .first()
                .is_some_and(|p| (*p - centre).length_squared() <= d2)
        });
    }

    /// All points with, where their voxel is planar, the plane's unit normal
    /// (from the voxel's covariance, or its neighbourhood's where its own
    /// gives none: the smallest eigenvalue well below the middle one; see
    /// [`VoxelMap::add`]). Same order as [`VoxelMap::points`].
    pub fn points_with_normals(&self) -> (Vec<DVec3>, Vec<Option<DVec3>>) {
        let mut keys: Vec<&VoxelKey> = self.cells.keys().collect();
        keys.sort();
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for k in keys {
            let cell = &self.cells[k];
            for &p in &cell.points {
                points.push(p);
                normals.push(cell.normal);
            }
        }
        (points, normals)
    }

    /// [`VoxelMap::points_with_normals`], and where each voxel's points
    /// start in them: the index [`NearestInMap`] searches.
    pub fn points_with_normals_indexed(
        &self,
    ) -> (Vec<DVec3>, Vec<Option<DVec3>>, NearestInMap<'_>) {
        let (points, normals) = self.points_with_normals();
        let mut keys: Vec<&VoxelKey> = self.cells.keys().collect();
        keys.sort();
        let mut starts = KeyMap::default();
        starts.reserve(keys.len());
        let mut at = 0u32;
        for k in keys {
            let len = self.cells[k].points.len() as u32;
            starts.insert(*k, (at, len));
            at += len;
        }
        let points_f32 = points.iter().map(|p| p.as_vec3().to_array()).collect();
        let index = NearestInMap {
            map: self,
            starts,
            points: points_f32,
        };
        (points, normals, index)
    }

    /// All points, in sorted voxel order.
    pub fn points(&self) -> Vec<DVec3> {
        let mut keys: Vec<&VoxelKey> = self.cells.keys().collect();
        keys.sort();
        keys.into_iter()
            .flat_map(|k| self.cells[k].points.iter().copied())
            .collect()
    }
}

impl VoxelMap {
    /// The plane normal of `p`'s voxel, if it is planar (see
    /// [`super::localizability`]).
    pub fn plane_normal_at(&self, p: DVec3) -> Option<DVec3> {
        self.cells.get(&voxel_key(p, self.voxel))?.normal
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
    let (values, vectors) = crate::linalg::symmetric_eigen(&covariance(pts));
    if values[0] > 0.05 * values[1] || values[1] <= 1e-12 {
        return None;
    }
    Some(DVec3::new(vectors[0][0], vectors[1][0], vectors[2][0]).normalize())
}

/// Exact nearest-neighbour search on the map's own voxels, the CPU path's
/// index for scan-to-map ICP (no tree to build per sweep): the same answer
/// as the k-d tree reference ([`crate::geometry::kdtree::KdTree`]'s
/// `knn_within` with k = 1): the point of least (f32 squared distance,
/// index) within the radius, over the points of
/// [`VoxelMap::points_with_normals_indexed`] as f32.
///
/// It visits the query's voxel, then rings of voxels around it, each voxel
/// only while the lower bound of its distance to the query (in f64, less a
/// margin for the f32 rounding of points near a voxel face) can still beat
/// or tie the best point found, or lies within the radius.
pub struct NearestInMap<'a> {
    map: &'a VoxelMap,
    starts: KeyMap<(u32, u32)>,
    /// The map's points as f32, in the order of the point arrays.
    pub points: Vec<[f32; 3]>,
}

/// Below the f32 resolution of coordinates within a few km, and far below
/// any voxel: bounds this much short of the truth only cost a visit.
const BOUND_MARGIN: f64 = 1e-3;

impl NearestInMap<'_> {
    /// The nearest map point's index for each query (`NONE` where nothing
    /// lies within `radius`), in parallel over the queries.
    pub fn nearest(&self, queries: &[[f32; 3]], radius: f32) -> Vec<u32> {
        use rayon::prelude::*;
        queries
            .par_iter()
            .map(|&q| self.nearest_one(q, radius))
            .collect()
    }

    fn nearest_one(&self, q: [f32; 3], radius: f32) -> u32 {
        use crate::geometry::kdtree::dist2;
        use crate::kernels::voxel_grid::NONE;
        let v = self.map.voxel;
        let r2 = radius * radius;
        let qd = DVec3::new(q[0] as f64, q[1] as f64, q[2] as f64);
        if !qd.is_finite() || radius.is_nan() || radius < 0.0 {
            return NONE;
        }
        let centre = voxel_key(qd, v);
        // Voxels further than this (in voxel steps) cannot hold a point
        // within the radius.
        let reach = (radius as f64 / v).ceil() as i32 + 1;
        let mut best = (f32::INFINITY, NONE);
        for ring in 0..=reach {
            // Every voxel of this ring is at least this far from the query.
            if ring > 0 {
                let to_face = (0..3)
                    .map(|a| {
                        let lo = [centre.0, centre.1, centre.2][a] as f64 * v;
                        (qd[a] - lo).min(lo + v - qd[a])
                    })
                    .fold(f64::INFINITY, f64::min);
                let bound = ((ring - 1) as f64 * v + to_face - BOUND_MARGIN).max(0.0);
                let b2 = bound * bound;
                if b2 > r2 as f64 || (best.1 != NONE && b2 > best.0 as f64) {
                    break;
                }
            }
            for dx in -ring..=ring {
                for dy in -ring..=ring {
                    for dz in -ring..=ring {
                        if dx.abs().max(dy.abs()).max(dz.abs()) != ring {
                            continue;
                        }
                        let key = (centre.0 + dx, centre.1 + dy, centre.2 + dz);
                        // This voxel's own lower bound.
                        let gap = |c: i32, a: usize| {
                            let lo = c as f64 * v;
                            (lo - qd[a]).max(qd[a] - (lo + v)).max(0.0)
                        };
                        let g = DVec3::new(gap(key.0, 0), gap(key.1, 1), gap(key.2, 2));
                        let bound = (g.length() - BOUND_MARGIN).max(0.0);
                        let b2 = bound * bound;
                        if b2 > r2 as f64 || (best.1 != NONE && b2 > best.0 as f64) {
                            continue;
                        }
                        let Some(&(start, len)) = self.starts.get(&key) else {
                            continue;
                        };
                        for i in start..start + len {
                            let d2 = dist2(self.points[i as usize], q);
                            if d2 <= r2 && (d2 < best.0 || (d2 == best.0 && i < best.1)) {
                                best = (d2, i);
                            }
                        }
                    }
                }
            }
        }
        best.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::kdtree::KdTree;
    use crate::kernels::voxel_grid::NONE;
    use crate::synth::rng::{hash3, unit};

    #[test]
    fn the_voxel_search_finds_what_the_k_d_tree_finds() {
        let u = |i: u64, k: u64| unit(hash3(7, i, k));
        // Surfaces, a cluster of duplicates, points on voxel faces, and
        // negative coordinates, in a map capped at 20 points per voxel.
        let mut points = Vec::new();
        for i in 0..20_000u64 {
            let (a, b) = (u(i, 0) * 30.0 - 15.0, u(i, 1) * 8.0 - 4.0);
            points.push(match i % 4 {
                0 => DVec3::new(a, b, 0.02 * u(i, 2)),
                1 => DVec3::new(a, 3.0 + 0.01 * u(i, 2), b + 4.0),
                2 => DVec3::new(a.round(), b, (u(i, 2) * 6.0).round() * 0.5),
                _ => DVec3::new(-2.5, 1.0, 1.0),
            });
        }
        let mut map = VoxelMap::new(1.0, 20);
        map.add(&points);
        let (pts, normals, near) = map.points_with_normals_indexed();
        assert_eq!(pts.len(), near.points.len());
        assert_eq!(pts.len(), normals.len());
        let tree = KdTree::new(&near.points);
        let queries: Vec<[f32; 3]> = (0..3000u64)
            .map(|i| {
                let q = DVec3::new(
                    u(i, 10) * 36.0 - 18.0,
                    u(i, 11) * 14.0 - 7.0,
                    u(i, 12) * 9.0 - 2.0,
                );
                // Some queries exactly on map points and on voxel faces.
                match i % 5 {
                    0 => near.points[(i as usize * 37) % near.points.len()],
                    1 => [q.x.round() as f32, q.y as f32, q.z as f32],
                    _ => q.as_vec3().to_array(),
                }
            })
            .collect();
        for radius in [0.05f32, 0.4, 1.0, 2.5, 6.0] {
            let got = near.nearest(&queries, radius);
            let mut found = 0;
            for (q, g) in queries.iter().zip(&got) {
                let want = tree
                    .knn_within(*q, 1, radius)
                    .0
                    .first()
                    .map_or(NONE, |b| b.1);
                assert_eq!(*g, want, "query {q:?} radius {radius}");
                found += (want != NONE) as usize;
            }
            assert!(found > 0, "radius {radius}: nothing found at all");
        }
        // Bad queries find nothing rather than panic.
        let bad = [[f32::NAN, 0.0, 0.0], [f32::INFINITY, 1.0, 1.0]];
        assert_eq!(near.nearest(&bad, 1.0), vec![NONE, NONE]);
        assert_eq!(near.nearest(&queries[..1], -1.0), vec![NONE]);
    }

    #[test]
    fn cached_normals_follow_the_points() {
        let mut map = VoxelMap::new(1.0, 20);
        let flat: Vec<DVec3> = (0..10)
            .map(|i| DVec3::new(0.1 * i as f64, 0.05 * (i * i % 7) as f64, 0.5))
            .collect();
        map.add(&flat);
        let n = map.plane_normal_at(DVec3::new(0.5, 0.5, 0.5)).unwrap();
        assert!(n.z.abs() > 0.999);
        // Points off the plane make the voxel non-planar: its normal goes.
        let off: Vec<DVec3> = (0..10)
            .map(|i| DVec3::new(0.5, 0.05 * i as f64, 0.05 + 0.09 * i as f64))
            .collect();
        map.add(&off);
        assert!(map.plane_normal_at(DVec3::new(0.5, 0.5, 0.5)).is_none());
        let (_, normals) = map.points_with_normals();
        assert!(normals.iter().all(|n| n.is_none()));
    }
}
