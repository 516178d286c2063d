//! The fast CPU path of tile binning: exactly
//! [`super::splat_intersect::bin_reference`]'s bins (checked in
//! `tests/splat_cpu_fast.rs`), with its three serial or allocating steps
//! replaced:
//! - the depth order is a parallel unstable sort of one u64 key per live
//!   record, `depth bits << 32 | index`: the keys are distinct, so the order
//!   is the reference's `(depth bits, index)` order whatever the sort;
//! - each Gaussian's tiles come from the reference's own [`tile_box`] and
//!   [`touches`] (so every pair is decided identically), written into one
//!   flat list per rayon chunk instead of one `Vec` per Gaussian;
//! - the per-tile counts and the scatter stay one ordered pass over the
//!   intersections (a few nanoseconds each), which is what keeps each
//!   tile's Gaussians in depth order.

use rayon::prelude::*;

use super::splat_intersect::{box_column, is_culled, tile_box, touches, TileBins};
use crate::splat::types::{Camera, Splat2d};

/// Depth-ranked Gaussians per rayon chunk of the tile pass: a chunk's
/// tests cost microseconds, so smaller chunks would schedule more than
/// they compute.
const CHUNK: usize = 512;

/// The live records by (depth bits, index), as
/// [`super::splat_intersect::depth_order`].
pub fn depth_order_cpu(splats: &[Splat2d]) -> Vec<u32> {
    let mut keys: Vec<u64> = splats
        .par_iter()
        .enumerate()
        .filter(|(_, s)| !is_culled(s))
        .map(|(i, s)| (s.depth.to_bits() as u64) << 32 | i as u64)
        .collect();
    keys.par_sort_unstable();
    keys.par_iter().map(|&k| k as u32).collect()
}

/// [`super::splat_intersect::bin_reference`] on every core (inputs as
/// [`super::splat_intersect::validate`] accepts them).
pub fn bin_cpu(splats: &[Splat2d], cam: &Camera) -> TileBins {
    let order = depth_order_cpu(splats);
    let tiles_x = cam.tiles_x();
    // Per chunk of ranks: the tiles of each of its Gaussians, back to back,
    // and how many each has.
    let chunks: Vec<(Vec<u32>, Vec<u32>)> = order
        .par_chunks(CHUNK)
        .map(|ranks| {
            let mut tiles = Vec::with_capacity(4 * ranks.len());
            let mut counts = Vec::with_capacity(ranks.len());
            for &g in ranks {
                let s = &splats[g as usize];
                let before = tiles.len();
                if let Some([x0, y0, w, h]) = tile_box(s, cam) {
                    for ty in y0..y0 + h {
                        for tx in (0..w).map(|k| box_column(x0, k, cam)) {
                            if touches(s, cam, tx, ty) {
                                tiles.push(ty * tiles_x + tx);
                            }
                        }
                    }
                }
                counts.push((tiles.len() - before) as u32);
            }
            (tiles, counts)
        })
        .collect();
    let n_tiles = (cam.tiles_x() * cam.tiles_y()) as usize;
    let mut per_tile = vec![0u32; n_tiles];
    for (tiles, _) in &chunks {
        for &t in tiles {
            per_tile[t as usize] += 1;
        }
    }
    let mut tile_ranges = Vec::with_capacity(n_tiles);
    let mut at = 0u32;
    for &c in &per_tile {
        tile_ranges.push([at, at + c]);
        at += c;
    }
    let mut next: Vec<u32> = tile_ranges.iter().map(|r| r[0]).collect();
    let mut gaussian_ids = vec![0u32; at as usize];
    let mut ranks = order.iter();
    for (tiles, counts) in &chunks {
        let mut tiles = tiles.iter();
        for &count in counts {
            let g = *ranks.next().expect("one count per ranked Gaussian");
            for &t in tiles.by_ref().take(count as usize) {
                gaussian_ids[next[t as usize] as usize] = g;
                next[t as usize] += 1;
            }
        }
    }
    TileBins {
        gaussian_ids,
        tile_ranges,
    }
}
