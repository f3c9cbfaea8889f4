//! Trajectory error metrics (as in Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM
//! Systems", 2012): absolute trajectory error after rigid alignment, and relative pose error.

use endo_odometry::kabsch::kabsch;
use nalgebra::{Isometry3, Point3};
use serde::Serialize;

/// One frame of an estimated trajectory next to the ground truth.
#[derive(Debug, Clone, Copy)]
pub struct PosePair {
    /// Frame number.
    pub seq: u64,
    /// Track segment of the estimate (poses of different segments are not chained).
    pub segment: u32,
    /// Estimated `T_world_camera`.
    pub estimate: Isometry3<f64>,
    /// True `T_world_camera`.
    pub truth: Isometry3<f64>,
}

/// The error figures of a trajectory.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct TrajectoryErrors {
    /// Poses compared.
    pub poses: usize,
    /// RMS of the position error after the best rigid alignment of the estimate to the truth,
    /// millimetres.
    pub ate_rmse_mm: f64,
    /// Largest position error after that alignment, millimetres.
    pub ate_max_mm: f64,
    /// RMS translation error of the motion between consecutive compared frames, millimetres.
    pub rpe_trans_mm: f64,
    /// RMS rotation error of that motion, degrees.
    pub rpe_rot_deg: f64,
    /// Consecutive pairs that went into the RPE.
    pub rpe_pairs: usize,
    /// The estimate's spread about its centroid (RMS distance of the positions) over the
    /// truth's: 1 for a trajectory at the true scale, whatever its drift; `None` for a camera
    /// that hardly moved (a true spread under 0.1 mm).
    pub scale_ratio: Option<f64>,
}

/// ATE and RPE of `pairs` (in frame order). Only the largest segment is aligned and compared,
/// since poses in different segments are not related by odometry.
pub fn trajectory_errors(pairs: &[PosePair]) -> TrajectoryErrors {
    let mut counts = std::collections::BTreeMap::new();
    for p in pairs {
        *counts.entry(p.segment).or_insert(0usize) += 1;
    }
    // The largest segment; the earliest among equals.
    let Some((&segment, _)) = counts.iter().max_by_key(|&(&s, &n)| (n, std::cmp::Reverse(s))) else {
        return TrajectoryErrors::default();
    };
    let sel: Vec<&PosePair> = pairs.iter().filter(|p| p.segment == segment).collect();
    let est: Vec<Point3<f64>> = sel.iter().map(|p| Point3::from(p.estimate.translation.vector)).collect();
    let tru: Vec<Point3<f64>> = sel.iter().map(|p| Point3::from(p.truth.translation.vector)).collect();
    // Align the estimate onto the truth. With too few or collinear positions (a still camera),
    // align by the first pose instead.
    let align = kabsch(&est, &tru, None).unwrap_or_else(|| sel[0].truth * sel[0].estimate.inverse());
    let mut sq = 0.0;
    let mut max: f64 = 0.0;
    for (e, t) in est.iter().zip(&tru) {
        let d = (align * e - t).norm();
        sq += d * d;
        max = max.max(d);
    }
    let spread = |p: &[Point3<f64>]| {
        let c = p.iter().fold(nalgebra::Vector3::zeros(), |a, q| a + q.coords) / p.len() as f64;
        (p.iter().map(|q| (q.coords - c).norm_squared()).sum::<f64>() / p.len() as f64).sqrt()
    };
    let true_spread = spread(&tru);
    let scale_ratio = (true_spread >= 0.1).then(|| spread(&est) / true_spread);
    let (mut tsq, mut rsq, mut n) = (0.0, 0.0, 0usize);
    for w in sel.windows(2) {
        if w[1].seq != w[0].seq + 1 {
            continue;
        }
        let de = w[0].estimate.inverse() * w[1].estimate;
        let dt = w[0].truth.inverse() * w[1].truth;
        let err = dt.inverse() * de;
        tsq += err.translation.vector.norm_squared();
        rsq += err.rotation.angle().to_degrees().powi(2);
        n += 1;
    }
    TrajectoryErrors {
        poses: sel.len(),
        ate_rmse_mm: (sq / sel.len() as f64).sqrt(),
        ate_max_mm: max,
        rpe_trans_mm: if n > 0 { (tsq / n as f64).sqrt() } else { 0.0 },
        rpe_rot_deg: if n > 0 { (rsq / n as f64).sqrt() } else { 0.0 },
        rpe_pairs: n,
        scale_ratio,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn a_rigidly_moved_copy_of_the_truth_has_no_error_and_an_offset_one_does() {
        let truth: Vec<_> = (0..50)
            .map(|i| {
                let t = f64::from(i) * 0.1;
                Isometry3::new(
                    Vector3::new(t.sin() * 10.0, t * 3.0, (t * 0.7).cos() * 5.0),
                    Vector3::new(0.0, t * 0.1, 0.0),
                )
            })
            .collect();
        let world = Isometry3::new(Vector3::new(5.0, -2.0, 1.0), Vector3::new(0.3, 0.1, -0.2));
        let pairs: Vec<_> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| PosePair { seq: i as u64, segment: 0, estimate: world * t, truth: *t })
            .collect();
        let e = trajectory_errors(&pairs);
        assert!(e.ate_rmse_mm < 1e-9 && e.rpe_trans_mm < 1e-9, "{e:?}");
        assert_eq!((e.poses, e.rpe_pairs), (50, 49));
        assert!((e.scale_ratio.expect("it moves") - 1.0).abs() < 1e-9, "{e:?}");
        // The same path at 1.5 times its size.
        let larger: Vec<_> = pairs
            .iter()
            .map(|p| {
                let mut q = *p;
                q.estimate.translation.vector *= 1.5;
                q
            })
            .collect();
        assert!((trajectory_errors(&larger).scale_ratio.expect("it moves") - 1.5).abs() < 1e-9);
        // A camera that stays put has no scale to compare.
        let still: Vec<_> = (0..10).map(|i| PosePair { seq: i, segment: 0, ..pairs[0] }).collect();
        assert_eq!(trajectory_errors(&still).scale_ratio, None);
        // Every estimate from frame 25 on moved 1 mm along the world's x: one jump.
        let bumped: Vec<_> = pairs
            .iter()
            .map(|p| {
                let mut q = *p;
                if p.seq >= 25 {
                    q.estimate = Isometry3::translation(1.0, 0.0, 0.0) * q.estimate;
                }
                q
            })
            .collect();
        let e = trajectory_errors(&bumped);
        assert!(e.ate_rmse_mm > 0.2 && e.ate_rmse_mm < 1.0, "{e:?}");
        assert!((e.rpe_trans_mm - (1.0f64 / 49.0).sqrt()).abs() < 1e-6, "one 1 mm jump in 49 pairs: {e:?}");
    }
}
