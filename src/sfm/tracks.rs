//! Feature tracks: the connected components of verified matches over all
//! keyframe pairs (union-find), so a point seen in keyframes 3, 4 and 9 is
//! one track even when only 3-4 and 4-9 were matched. Merging through loop
//! pairs happens here too.
//!
//! A component may hold two features of the same keyframe (two repeated
//! windows chained by matches); a track keeps only the first such feature
//! per keyframe (lowest feature index), because one 3-D point projects to
//! one place per rig.

use crate::sfm::matching::VerifiedPair;

/// A global feature id: (keyframe, feature index).
pub type FeatureRef = (u32, u32);

#[derive(Debug, Clone, Default)]
pub struct Tracks {
    /// Each track's features, sorted by keyframe, at most one per keyframe.
    pub tracks: Vec<Vec<FeatureRef>>,
    /// `track_of[keyframe][feature]`.
    pub track_of: Vec<Vec<Option<u32>>>,
    /// Features dropped because their track already had one in that keyframe.
    pub conflicts: usize,
}

struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let up = self.parent[self.parent[x as usize] as usize];
            self.parent[x as usize] = up;
            x = up;
        }
        x
    }

    /// The smaller root wins, so the result does not depend on union order.
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            self.parent[hi as usize] = lo;
        }
    }
}

/// Build tracks over keyframes with `feature_counts[k]` features each.
pub fn build(feature_counts: &[usize], pairs: &[VerifiedPair]) -> Tracks {
    let mut offset = Vec::with_capacity(feature_counts.len() + 1);
    let mut total = 0u32;
    for &c in feature_counts {
        offset.push(total);
        total += c as u32;
    }
    offset.push(total);
    let mut uf = UnionFind {
        parent: (0..total).collect(),
    };
    let mut matched = vec![false; total as usize];
    for p in pairs {
        for &(fa, fb) in &p.matches {
            let (ga, gb) = (offset[p.a] + fa, offset[p.b] + fb);
            matched[ga as usize] = true;
            matched[gb as usize] = true;
            uf.union(ga, gb);
        }
    }
    // Group by root in global-id order: deterministic track numbering.
    let mut track_index = std::collections::HashMap::new();
    let mut tracks: Vec<Vec<FeatureRef>> = Vec::new();
    let mut track_of: Vec<Vec<Option<u32>>> =
        feature_counts.iter().map(|&c| vec![None; c]).collect();
    let mut conflicts = 0;
    for (k, &c) in feature_counts.iter().enumerate() {
        for f in 0..c as u32 {
            let g = offset[k] + f;
            if !matched[g as usize] {
                continue;
            }
            let root = uf.find(g);
            let t = *track_index.entry(root).or_insert_with(|| {
                tracks.push(Vec::new());
                (tracks.len() - 1) as u32
            });
            let track = &mut tracks[t as usize];
            if track.last().is_some_and(|&(kk, _)| kk == k as u32) {
                conflicts += 1;
                continue;
            }
            track.push((k as u32, f));
            track_of[k][f as usize] = Some(t);
        }
    }
    Tracks {
        tracks,
        track_of,
        conflicts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::Se3;

    fn pair(a: usize, b: usize, m: &[(u32, u32)]) -> VerifiedPair {
        VerifiedPair {
            a,
            b,
            matches: m.to_vec(),
            candidates: m.len(),
            b_from_a: Se3::IDENTITY,
            loop_pair: false,
        }
    }

    #[test]
    fn chains_merge_and_conflicts_are_dropped() {
        // 0:1 - 1:0 - 2:2, and a loop 0:1 - 2:2 closing the same track;
        // 0:0 - 1:1 - 0:2 puts two features of keyframe 0 in one component.
        let t = build(
            &[3, 2, 3],
            &[
                pair(0, 1, &[(1, 0), (0, 1)]),
                pair(1, 2, &[(0, 2)]),
                pair(0, 2, &[(1, 2)]),
                pair(0, 1, &[(2, 1)]),
            ],
        );
        assert_eq!(t.tracks.len(), 2);
        let a = t.track_of[0][1].unwrap() as usize;
        assert_eq!(t.tracks[a], vec![(0, 1), (1, 0), (2, 2)]);
        let b = t.track_of[0][0].unwrap() as usize;
        assert_eq!(t.tracks[b], vec![(0, 0), (1, 1)]);
        assert_eq!(t.track_of[0][2], None);
        assert_eq!(t.conflicts, 1);
        assert_eq!(t.track_of[1][0], Some(a as u32));
    }
}
