//! Descriptor matching: brute-force Hamming with Lowe's ratio test and a mutual (cross) check,
//! optionally gated by image distance.

use crate::features::{Descriptor, Keypoint, hamming};

/// A match of query keypoint `query` with train (reference) keypoint `train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Match {
    /// Index into the query (current frame) keypoints.
    pub query: u16,
    /// Index into the train (reference) keypoints.
    pub train: u16,
    /// Hamming distance.
    pub distance: u32,
}

/// Matching settings.
#[derive(Debug, Clone, Copy)]
pub struct MatchParams {
    /// Best distance must be below `ratio` × second best.
    pub ratio: f32,
    /// Largest accepted distance.
    pub max_hamming: u32,
    /// Largest image displacement in pixels between the two keypoints (`f32::INFINITY`: none).
    pub max_disparity_px: f32,
}

/// A matcher with buffers for up to `capacity` keypoints per side.
#[derive(Debug)]
pub struct Matcher {
    best_for_train: Vec<(u32, u16)>,
    best_of_query: Vec<(u32, u32, u16)>,
}

impl Matcher {
    /// Buffers for up to `capacity` keypoints on each side.
    pub fn with_capacity(capacity: usize) -> Self {
        Self { best_for_train: Vec::with_capacity(capacity), best_of_query: Vec::with_capacity(capacity) }
    }

    /// Writes the mutual, ratio-tested matches into `out` (cleared first, never grown).
    pub fn match_into(
        &mut self,
        query: (&[Keypoint], &[Descriptor]),
        train: (&[Keypoint], &[Descriptor]),
        p: &MatchParams,
        out: &mut Vec<Match>,
    ) {
        out.clear();
        let (qk, qd) = query;
        let (tk, td) = train;
        let nt = tk.len().min(td.len()).min(self.best_for_train.capacity()).min(usize::from(u16::MAX));
        let nq = qk.len().min(qd.len()).min(self.best_of_query.capacity()).min(usize::from(u16::MAX));
        self.best_for_train.clear();
        self.best_for_train.resize(nt, (u32::MAX, u16::MAX));
        self.best_of_query.clear();
        self.best_of_query.resize(nq, (u32::MAX, u32::MAX, u16::MAX));
        let gate2 = p.max_disparity_px * p.max_disparity_px;
        // One pass: the best and second best train keypoint of every query, and the best query
        // of every train keypoint (for the cross-check, decided after the pass).
        for i in 0..nq {
            let (mut b1, mut b2, mut bj) = (u32::MAX, u32::MAX, usize::MAX);
            for j in 0..nt {
                let (dx, dy) = (qk[i].x - tk[j].x, qk[i].y - tk[j].y);
                if dx * dx + dy * dy > gate2 {
                    continue;
                }
                let d = hamming(&qd[i], &td[j]);
                if d < self.best_for_train[j].0 {
                    self.best_for_train[j] = (d, i as u16);
                }
                if d < b1 {
                    (b2, b1, bj) = (b1, d, j);
                } else if d < b2 {
                    b2 = d;
                }
            }
            self.best_of_query[i] = (b1, b2, bj as u16);
        }
        for i in 0..nq {
            let (b1, b2, bj) = self.best_of_query[i];
            let bj = usize::from(bj);
            if b1 == u32::MAX || b1 > p.max_hamming {
                continue;
            }
            let ratio_ok = b2 == u32::MAX || (b1 as f32) < p.ratio * b2 as f32;
            let mutual = self.best_for_train[bj].1 == i as u16;
            if ratio_ok && mutual && out.len() < out.capacity() {
                out.push(Match { query: i as u16, train: bj as u16, distance: b1 });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kp(x: f32) -> Keypoint {
        Keypoint { x, y: 0.0, score: 1.0, angle: 0.0 }
    }

    #[test]
    fn mutual_ratio_tested_matches_only() {
        let a = [0u64, 0, 0, 0];
        let b = [u64::MAX, 0, 0, 0];
        let c = [0u64, u64::MAX, 0, 0];
        let near_a = [0b111u64, 0, 0, 0];
        let query = ([kp(0.0), kp(1.0), kp(2.0)], [a, b, near_a]);
        let train = ([kp(0.0), kp(1.0), kp(2.0)], [a, b, c]);
        let mut m = Matcher::with_capacity(8);
        let mut out = Vec::with_capacity(8);
        let p = MatchParams { ratio: 0.8, max_hamming: 64, max_disparity_px: f32::INFINITY };
        m.match_into((&query.0, &query.1), (&train.0, &train.1), &p, &mut out);
        // Query 2 (near a) also prefers train 0, but train 0's best is query 0: no cross-check.
        assert_eq!(out, vec![Match { query: 0, train: 0, distance: 0 }, Match { query: 1, train: 1, distance: 0 }]);

        // An ambiguous query (two equally good train keypoints) fails the ratio test.
        let train2 = ([kp(0.0), kp(1.0)], [a, a]);
        m.match_into((&query.0[..1], &query.1[..1]), (&train2.0, &train2.1), &p, &mut out);
        assert!(out.is_empty());

        // The gate removes far keypoints.
        let gated = MatchParams { max_disparity_px: 0.5, ..p };
        let far = ([kp(10.0)], [a]);
        m.match_into((&query.0[..1], &query.1[..1]), (&far.0, &far.1), &gated, &mut out);
        assert!(out.is_empty());
    }
}
