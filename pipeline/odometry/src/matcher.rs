//! Descriptor matching: brute-force Hamming with Lowe's ratio test and a mutual (cross) check,
//! optionally gated by image distance. With a gate, the train keypoints are bucketed into a grid
//! of cells about the gate's size, and each query compares only those of the cells its gate
//! overlaps: the same matches as comparing every pair, at a fraction of the comparisons.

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

/// Cells of the gated search's grid along each axis, at most.
const MAX_CELLS: usize = 64;

/// A matcher with buffers for up to `capacity` keypoints per side.
#[derive(Debug)]
pub struct Matcher {
    best_for_train: Vec<(u32, u16)>,
    best_of_query: Vec<(u32, u32, u16)>,
    /// The gated search's grid: train keypoint indices by cell (row-major), cell `c` holding
    /// `by_cell[cell_start[c]..cell_start[c + 1]]`, and each train keypoint's cell.
    cell_start: Vec<u32>,
    by_cell: Vec<u16>,
    cell_of: Vec<u32>,
}

/// The gated search's grid over the image: cell `(cx, cy)` covers `origin + cell · (cx, cy)`
/// and the next `cell` pixels along each axis.
#[derive(Debug, Clone, Copy)]
struct Grid {
    origin: (f32, f32),
    cell: f32,
    cols: usize,
    rows: usize,
}

impl Grid {
    /// The cells' range along one axis (inclusive) that `[lo, hi]` overlaps, clamped to the grid.
    fn span(&self, lo: f32, hi: f32, origin: f32, n: usize) -> (usize, usize) {
        let at = |v: f32| ((v - origin) / self.cell).floor().clamp(0.0, (n - 1) as f32) as usize;
        (at(lo), at(hi))
    }
}

impl Matcher {
    /// Buffers for up to `capacity` keypoints on each side.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            best_for_train: Vec::with_capacity(capacity),
            best_of_query: Vec::with_capacity(capacity),
            cell_start: Vec::with_capacity(MAX_CELLS * MAX_CELLS + 1),
            by_cell: Vec::with_capacity(capacity),
            cell_of: Vec::with_capacity(capacity),
        }
    }

    /// Buckets the first `nt` train keypoints into a grid covering the queries' bounding box
    /// grown by `gate`; train keypoints outside it are farther than `gate` from every query and
    /// left out. `None` when there is nothing to bucket.
    fn bucket(&mut self, qk: &[Keypoint], tk: &[Keypoint], gate: f32) -> Option<Grid> {
        let (mut x0, mut y0, mut x1, mut y1) = (f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY);
        for k in qk {
            (x0, y0, x1, y1) = (x0.min(k.x), y0.min(k.y), x1.max(k.x), y1.max(k.y));
        }
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) || tk.is_empty() {
            return None;
        }
        let (x0, y0, x1, y1) = (x0 - gate, y0 - gate, x1 + gate, y1 + gate);
        let cell = gate.max((x1 - x0) / MAX_CELLS as f32).max((y1 - y0) / MAX_CELLS as f32).max(1.0);
        let n = |extent: f32| ((extent / cell).floor() as usize + 1).min(MAX_CELLS);
        let grid = Grid { origin: (x0, y0), cell, cols: n(x1 - x0), rows: n(y1 - y0) };
        let cells = grid.cols * grid.rows;
        self.cell_start.clear();
        self.cell_start.resize(cells + 1, 0);
        self.cell_of.clear();
        for k in tk {
            let inside = k.x >= x0 && k.x <= x1 && k.y >= y0 && k.y <= y1;
            let c = if inside {
                let (cx, _) = grid.span(k.x, k.x, x0, grid.cols);
                let (cy, _) = grid.span(k.y, k.y, y0, grid.rows);
                cy * grid.cols + cx
            } else {
                cells
            };
            self.cell_of.push(c as u32);
            self.cell_start[c] += 1;
        }
        // Counts to starts (the last entry counts those left out, which no cell reaches), then
        // the indices in ascending order within each cell.
        let mut total = 0u32;
        for s in self.cell_start.iter_mut() {
            (*s, total) = (total, total + *s);
        }
        self.by_cell.clear();
        self.by_cell.resize(tk.len(), 0);
        for (j, &c) in self.cell_of.iter().enumerate() {
            let c = c as usize;
            if c < cells {
                self.by_cell[self.cell_start[c] as usize] = j as u16;
                self.cell_start[c] += 1;
            }
        }
        // Each start was moved to its cell's end, the next cell's start: shift them back.
        for c in (1..=cells).rev() {
            self.cell_start[c] = self.cell_start[c - 1];
        }
        self.cell_start[0] = 0;
        Some(grid)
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
        // of every train keypoint (for the cross-check, decided after the pass). The order in
        // which a query meets the train keypoints decides nothing: of equally good ones the
        // lowest index is its best, and the queries keep their order.
        let grid = if gate2.is_finite() { self.bucket(&qk[..nq], &tk[..nt], p.max_disparity_px) } else { None };
        for i in 0..nq {
            let (mut b1, mut b2, mut bj) = (u32::MAX, u32::MAX, usize::MAX);
            let mut visit = |j: usize, best_for_train: &mut [(u32, u16)]| {
                let (dx, dy) = (qk[i].x - tk[j].x, qk[i].y - tk[j].y);
                // (A position that is not a number is never within the gate.)
                if !(dx * dx + dy * dy <= gate2) {
                    return;
                }
                let d = hamming(&qd[i], &td[j]);
                if d < best_for_train[j].0 {
                    best_for_train[j] = (d, i as u16);
                }
                if d < b1 || (d == b1 && j < bj) {
                    (b2, b1, bj) = (b1, d, j);
                } else if d < b2 {
                    b2 = d;
                }
            };
            match grid {
                Some(g) => {
                    let gate = p.max_disparity_px;
                    let (cx0, cx1) = g.span(qk[i].x - gate, qk[i].x + gate, g.origin.0, g.cols);
                    let (cy0, cy1) = g.span(qk[i].y - gate, qk[i].y + gate, g.origin.1, g.rows);
                    for cy in cy0..=cy1 {
                        let (a, b) = (cy * g.cols + cx0, cy * g.cols + cx1 + 1);
                        // Cells of one grid row are contiguous in `by_cell`.
                        let (from, to) = (self.cell_start[a] as usize, self.cell_start[b] as usize);
                        for &j in &self.by_cell[from..to] {
                            visit(usize::from(j), &mut self.best_for_train);
                        }
                    }
                }
                None => {
                    for j in 0..nt {
                        visit(j, &mut self.best_for_train);
                    }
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

    /// Every pair compared, train keypoints in index order: what the gated grid must reproduce.
    fn every_pair(q: (&[Keypoint], &[Descriptor]), t: (&[Keypoint], &[Descriptor]), p: &MatchParams) -> Vec<Match> {
        let gate2 = p.max_disparity_px * p.max_disparity_px;
        let mut best_for_train = vec![(u32::MAX, usize::MAX); t.0.len()];
        let mut best = Vec::new();
        for (i, (qk, qd)) in q.0.iter().zip(q.1).enumerate() {
            let (mut b1, mut b2, mut bj) = (u32::MAX, u32::MAX, usize::MAX);
            for (j, (tk, td)) in t.0.iter().zip(t.1).enumerate() {
                let (dx, dy) = (qk.x - tk.x, qk.y - tk.y);
                if !(dx * dx + dy * dy <= gate2) {
                    continue;
                }
                let d = hamming(qd, td);
                if d < best_for_train[j].0 {
                    best_for_train[j] = (d, i);
                }
                if d < b1 {
                    (b2, b1, bj) = (b1, d, j);
                } else if d < b2 {
                    b2 = d;
                }
            }
            best.push((b1, b2, bj));
        }
        let mut out = Vec::new();
        for (i, &(b1, b2, bj)) in best.iter().enumerate() {
            if b1 <= p.max_hamming && (b2 == u32::MAX || (b1 as f32) < p.ratio * b2 as f32) && best_for_train[bj].1 == i
            {
                out.push(Match { query: i as u16, train: bj as u16, distance: b1 });
            }
        }
        out
    }

    #[test]
    fn the_gated_grid_finds_the_matches_of_comparing_every_pair() {
        let mut state = 0x1234_5678_9abc_def1u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut m = Matcher::with_capacity(600);
        let mut out = Vec::with_capacity(600);
        let mut total = 0;
        for round in 0..12 {
            let n = 50 + 45 * round;
            // Few distinct descriptors, so that many distances tie; a train keypoint is the
            // query's descriptor with a few bits flipped.
            let pool: Vec<Descriptor> = (0..8).map(|_| [next(), next(), next(), next()]).collect();
            let mut kp = |spread: f32| Keypoint {
                x: (next() % 10_000) as f32 / 10_000.0 * spread,
                y: (next() % 10_000) as f32 / 10_000.0 * spread * 0.75,
                score: 1.0,
                angle: 0.0,
            };
            let qk: Vec<Keypoint> = (0..n).map(|_| kp(640.0)).collect();
            let mut tk: Vec<Keypoint> = qk.iter().map(|k| Keypoint { x: k.x + 9.0, y: k.y - 7.0, ..*k }).collect();
            tk.iter_mut().step_by(5).for_each(|k| *k = kp(700.0));
            tk[0] = Keypoint { x: 1e9, y: 1e9, ..tk[0] }; // predicted behind the camera
            tk[1].x = f32::NAN;
            let qd: Vec<Descriptor> = (0..n).map(|i| pool[i % pool.len()]).collect();
            let td: Vec<Descriptor> = qd.iter().map(|d| [d[0] ^ (next() & 0x0101), d[1], d[2], d[3]]).collect();
            for gate in [4.0f32, 12.5, 40.0, 300.0, f32::INFINITY] {
                for ratio in [0.8f32, 1.0] {
                    let p = MatchParams { ratio, max_hamming: 64, max_disparity_px: gate };
                    m.match_into((&qk, &qd), (&tk, &td), &p, &mut out);
                    let want = every_pair((&qk, &qd), (&tk, &td), &p);
                    assert_eq!(out, want, "round {round}, gate {gate}, ratio {ratio}");
                    total += out.len();
                }
            }
        }
        assert!(total > 1000, "the keypoints should match: {total}");
    }
}
