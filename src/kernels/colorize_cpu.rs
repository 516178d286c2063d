//! The CPU path of colorize: the reference's per-point steps
//! (`colorize::Frame`), in parallel over the points. Each frame's depth
//! buffer is a minimum (an atomic `fetch_min` per footprint pixel, which no
//! order of the points changes) and each point's best frame is its own, so
//! the result is the reference's, word for word, on any number of threads
//! (`tests/cpu_fast_paths.rs`).

use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;

use super::colorize::{ColorizeOptions, Colours, Frame, View};
use crate::error::Result;

/// Points per rayon task: a frame's pass over a point is a few hundred
/// nanoseconds, so smaller tasks would cost more in scheduling than they share.
const MIN_TASK: usize = 1 << 12;

/// `colorize_reference` on every core. Views are consumed one at a time.
pub fn colorize_cpu(
    points: &[[f32; 3]],
    views: impl IntoIterator<Item = Result<View>>,
    opts: &ColorizeOptions,
) -> Result<Colours> {
    let mut out = Colours::unseen(points.len());
    let mut depth: Vec<AtomicU32> = Vec::new();
    for (f, view) in views.into_iter().enumerate() {
        let view = view?;
        let frame = Frame::new(&view, opts)?;
        // One buffer for all frames of a size: cleared, not reallocated.
        depth.resize_with(frame.depth_words(), || AtomicU32::new(0));
        depth
            .par_iter()
            .with_min_len(MIN_TASK)
            .for_each(|d| d.store(f32::MAX.to_bits(), Ordering::Relaxed));
        points.par_iter().with_min_len(MIN_TASK).for_each(|&p| {
            frame.splat(p, opts, |k, bits| {
                depth[k].fetch_min(bits, Ordering::Relaxed);
            })
        });
        // Rayon's join at the end of the pass orders these reads after every write.
        let words: Vec<u32> = depth
            .par_iter()
            .with_min_len(MIN_TASK)
            .map(|d| d.load(Ordering::Relaxed))
            .collect();
        (&mut out.colour, &mut out.range, &mut out.frame, points)
            .into_par_iter()
            .with_min_len(MIN_TASK)
            .for_each(|(colour, range, chosen, &p)| {
                if let Some((c, r)) = frame.shade(p, &words, *range, opts) {
                    *colour = c;
                    *range = r;
                    *chosen = f as u32;
                }
            });
    }
    Ok(out)
}
