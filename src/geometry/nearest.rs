//! The k nearest *other* points of every point of a cloud, with no radius
//! bound, on the neighbour index of [`crate::kernels::voxel_grid`] (GPU
//! voxel grid or CPU k-d tree, whichever `compute` holds).
//!
//! The index answers "k nearest within r" for r up to its voxel. A point
//! whose k nearest others all lie within r has its answer (every point
//! outside r is farther than every point inside), so the search runs in
//! rounds: build the index at voxel r, query the points not yet answered,
//! double r, until every point is answered or r covers the cloud's
//! bounding box. The first radius is a spacing estimate, which only decides
//! how many rounds it takes, never the answer. Both index paths order
//! results by (f32 squared distance, index), so the result is the same on
//! either device and however the queries are split.

use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::kernels::voxel_grid::{NeighbourIndex, MAX_K, NONE};

/// `k` slots per point: the nearest other points by (squared distance,
/// index); slots past the number of other points hold index [`NONE`] and
/// distance `f32::MAX`.
#[derive(Debug, Clone, PartialEq)]
pub struct NearestOthers {
    pub k: usize,
    pub index: Vec<u32>,
    pub dist2: Vec<f32>,
}

impl NearestOthers {
    /// Point `i`'s neighbours as (index, squared distance), nearest first.
    pub fn of(&self, i: usize) -> impl Iterator<Item = (u32, f32)> + '_ {
        let r = i * self.k..(i + 1) * self.k;
        self.index[r.clone()]
            .iter()
            .zip(&self.dist2[r])
            .filter(|(&j, _)| j != NONE)
            .map(|(&j, &d)| (j, d))
    }
}

/// The voxel grid indexes cells by `coordinate / voxel` in i32 with room to
/// spare (`voxel_grid::MAX_VOXEL_INDEX` is 2^30): keep a factor of two.
const MIN_VOXEL_OVER_MAGNITUDE: f32 = 1.0 / (1u32 << 29) as f32;

/// The k nearest other points of each point (see the module docs). Points
/// must be finite; `k` at most `MAX_K - 1` (the point itself takes a slot
/// of the index query).
pub fn nearest_others(compute: &Compute, points: &[[f32; 3]], k: usize) -> Result<NearestOthers> {
    if k + 1 > MAX_K {
        return Err(Error::InvalidArgument(format!(
            "nearest_others: k = {k} exceeds {}",
            MAX_K - 1
        )));
    }
    let n = points.len();
    let mut out = NearestOthers {
        k,
        index: vec![NONE; n * k],
        dist2: vec![f32::MAX; n * k],
    };
    if n < 2 || k == 0 {
        return Ok(out);
    }
    let (mut lo, mut hi, mut magnitude) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3], 0f32);
    for (i, p) in points.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "nearest_others: point {i} {p:?} is not finite"
            )));
        }
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
            magnitude = magnitude.max(p[a].abs());
        }
    }
    let diagonal = (0..3)
        .map(|a| ((hi[a] - lo[a]) as f64).powi(2))
        .sum::<f64>()
        .sqrt() as f32;
    // Points on surfaces (what LiDAR and SfM see) are spaced about
    // diagonal / sqrt(n); start at half that and grow. The diagonal here
    // leaves out the farthest 0.5 % on each side of each axis: a few far
    // points (an SfM cloud's sky) would otherwise set a start radius that
    // puts hundreds of points in every cell of the dense part.
    let floor = (magnitude * MIN_VOXEL_OVER_MAGNITUDE).max(f32::MIN_POSITIVE);
    // Every pairwise distance (rounded in f32) is within `cover`.
    let cover = diagonal * 1.001 + floor;
    let mut radius = (robust_diagonal(points) / (2.0 * (n as f32).sqrt()))
        .max(floor)
        .min(cover);
    let mut pending: Vec<u32> = (0..n as u32).collect();
    loop {
        // The last round: every point lies within the radius of every other.
        let last = radius >= cover;
        let index = NeighbourIndex::build(compute, points, radius)?;
        let queries: Vec<[f32; 3]> = pending.iter().map(|&i| points[i as usize]).collect();
        let found = index.knn(&queries, k + 1, radius)?;
        let mut still = Vec::new();
        for (q, &i) in pending.iter().enumerate() {
            let others: Vec<(u32, f32)> = found.of(q).filter(|&(j, _)| j != i).take(k).collect();
            if others.len() < k && !last {
                still.push(i);
                continue;
            }
            let i = i as usize;
            for (t, (j, d)) in others.into_iter().enumerate() {
                out.index[i * k + t] = j;
                out.dist2[i * k + t] = d;
            }
        }
        tracing::debug!(
            radius,
            queried = pending.len(),
            unanswered = still.len(),
            "nearest_others round"
        );
        if still.is_empty() {
            return Ok(out);
        }
        // While many points are open, double (each round's queries cost
        // about the points within the radius); once only stragglers are
        // left, the index build dominates a round, so grow faster.
        let growth = if still.len() * 256 > n { 2.0 } else { 8.0 };
        pending = still;
        radius = (radius * growth).min(cover);
    }
}

/// The diagonal of the box between the 0.5 % and 99.5 % quantiles of each
/// coordinate (the whole box for small clouds).
fn robust_diagonal(points: &[[f32; 3]]) -> f32 {
    let n = points.len();
    let cut = n / 200;
    let mut sum = 0f64;
    let mut values = Vec::with_capacity(n);
    for a in 0..3 {
        values.clear();
        values.extend(points.iter().map(|p| p[a]));
        let (_, &mut lo, _) = values.select_nth_unstable_by(cut, f32::total_cmp);
        let (_, &mut hi, _) = values.select_nth_unstable_by(n - 1 - cut, f32::total_cmp);
        sum += ((hi - lo) as f64).powi(2);
    }
    sum.sqrt() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::kdtree::dist2;

    fn brute(points: &[[f32; 3]], k: usize) -> NearestOthers {
        let n = points.len();
        let mut out = NearestOthers {
            k,
            index: vec![NONE; n * k],
            dist2: vec![f32::MAX; n * k],
        };
        for i in 0..n {
            let mut all: Vec<(f32, u32)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (dist2(points[i], points[j]), j as u32))
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for (t, (d, j)) in all.into_iter().take(k).enumerate() {
                out.index[i * k + t] = j;
                out.dist2[i * k + t] = d;
            }
        }
        out
    }

    #[test]
    fn matches_brute_force_with_outliers_duplicates_and_tiny_clouds() {
        // A dense patch, far outliers (many doubling rounds), duplicates.
        let mut pts: Vec<[f32; 3]> = (0..400u32)
            .map(|i| {
                let f = (i.wrapping_mul(2654435761) % 1000) as f32 / 100.0;
                let g = (i.wrapping_mul(40503) % 700) as f32 / 70.0;
                [f, g, 0.01 * (i % 3) as f32]
            })
            .collect();
        pts.extend([[500.0, -300.0, 20.0], [-800.0, 10.0, 0.0], [1.0, 1.0, 0.0]]);
        pts.extend(std::iter::repeat_n([2.5, 2.5, 0.0], 6));
        for k in [1, 3, 5] {
            assert_eq!(
                nearest_others(&Compute::Cpu, &pts, k).unwrap(),
                brute(&pts, k),
                "k = {k}"
            );
        }
        for small in [&pts[..1], &pts[..2], &pts[..3], &pts[..4]] {
            assert_eq!(
                nearest_others(&Compute::Cpu, small, 3).unwrap(),
                brute(small, 3)
            );
        }
        let same = vec![[7.0f32, 7.0, 7.0]; 5];
        assert_eq!(
            nearest_others(&Compute::Cpu, &same, 3).unwrap(),
            brute(&same, 3)
        );
        assert!(nearest_others(&Compute::Cpu, &[[f32::NAN, 0.0, 0.0]; 3], 3).is_err());
    }
}
