//! Rigid registration of matched 3D points: the Kabsch algorithm (SVD, with the reflection fix)
//! inside RANSAC with an adaptive iteration count, refined on the inliers.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The rigid transform `T` minimising `Σ ‖q_i − T p_i‖²` over the pairs picked by `idx`
/// (all pairs when `idx` is `None`). `None` when the points are degenerate (fewer than three,
/// or collinear) or the result is not finite.
pub fn kabsch(p: &[Point3<f64>], q: &[Point3<f64>], idx: Option<&[u16]>) -> Option<Isometry3<f64>> {
    let n = idx.map_or(p.len().min(q.len()), <[u16]>::len);
    if n < 3 {
        return None;
    }
    let at = |k: usize| idx.map_or(k, |i| usize::from(i[k]));
    let (mut pc, mut qc) = (Vector3::zeros(), Vector3::zeros());
    for k in 0..n {
        pc += p[at(k)].coords;
        qc += q[at(k)].coords;
    }
    pc /= n as f64;
    qc /= n as f64;
    let mut h = Matrix3::zeros();
    for k in 0..n {
        h += (p[at(k)].coords - pc) * (q[at(k)].coords - qc).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let s = svd.singular_values;
    // Singular values are sorted in decreasing order; a vanishing second one means the points
    // lie on a line, about which the rotation is undetermined.
    let (s0, s1) = (s.max(), {
        let mut sorted = [s[0], s[1], s[2]];
        sorted.sort_by(|a, b| b.total_cmp(a));
        sorted[1]
    });
    if !(s0 > 0.0) || s1 < 1e-9 * s0 {
        return None;
    }
    let v = v_t.transpose();
    // Reflection fix: if V Uᵀ is a reflection, flip the axis of the smallest singular value.
    let d = (v * u.transpose()).determinant().signum();
    let mut smallest = 0;
    for k in 1..3 {
        if s[k] < s[smallest] {
            smallest = k;
        }
    }
    let mut diag = Matrix3::identity();
    diag[(smallest, smallest)] = d;
    let r = v * diag * u.transpose();
    let t = qc - r * pc;
    if !(r.iter().all(|x| x.is_finite()) && t.iter().all(|x| x.is_finite())) {
        return None;
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Some(Isometry3::from_parts(Translation3::from(t), rotation))
}

/// The factor that brings the spread of `q` to that of `p` over the pairs picked by `idx`:
/// `sqrt(Σ ‖p_i − p̄‖² / Σ ‖q_i − q̄‖²)`. Under a rigid motion the spreads are equal, so for two
/// views of the same points whose depths are each known only up to a scale, it is the ratio of
/// those scales (symmetric in the noise of both sides, unlike a similarity fit's scale, which a
/// noisy `q` shrinks). `None` for fewer than three pairs, a vanishing spread or a result that
/// is not finite.
pub fn spread_ratio(p: &[Point3<f64>], q: &[Point3<f64>], idx: &[u16]) -> Option<f64> {
    if idx.len() < 3 || idx.iter().any(|&i| usize::from(i) >= p.len().min(q.len())) {
        return None;
    }
    let n = idx.len() as f64;
    let centre = |s: &[Point3<f64>]| idx.iter().fold(Vector3::zeros(), |a, &i| a + s[usize::from(i)].coords) / n;
    let (pc, qc) = (centre(p), centre(q));
    let spread = |s: &[Point3<f64>], c: Vector3<f64>| {
        idx.iter().map(|&i| (s[usize::from(i)].coords - c).norm_squared()).sum::<f64>()
    };
    let (sp, sq) = (spread(p, pc), spread(q, qc));
    let r = (sp / sq).sqrt();
    (sq > 1e-12 * sp.max(1e-300) && r.is_finite() && r > 0.0).then_some(r)
}

/// Noise model of [`refine_reprojection`].
#[derive(Debug, Clone, Copy)]
pub struct RefineParams {
    /// Standard deviation of a keypoint's position, normalised image units (pixels / focal
    /// length).
    pub sigma: f64,
    /// Standard deviation of the current frame's depth: this many millimetres ...
    pub depth_mm: f64,
    /// ... plus this fraction of the depth. The depth term's weight falls with the estimator's
    /// expected error, so the true depth holds the motion along the view axis (which the
    /// image alone measures poorly) while a rough estimate barely moves the pose.
    pub depth_rel: f64,
    /// Residuals (whitened, in standard deviations) beyond this count linearly (Huber).
    pub huber: f64,
    /// Gauss–Newton iterations at most.
    pub iterations: usize,
}

/// The whitened residual of pair `i` under `t`: image error over `sigma` (2), depth error over
/// its standard deviation (1; 0 without a depth). `None` behind the camera.
fn whitened(
    t: &Isometry3<f64>,
    p: &Point3<f64>,
    seen: (f64, f64),
    z: f64,
    prm: &RefineParams,
) -> Option<(Point3<f64>, [f64; 3], f64)> {
    let c = t * p;
    if !(c.z > 1e-6) {
        return None;
    }
    let sz = prm.depth_mm + prm.depth_rel * z.abs();
    let wz = if z.is_finite() && sz > 0.0 { 1.0 / sz } else { 0.0 };
    let r = [
        (c.x / c.z - seen.0) / prm.sigma,
        (c.y / c.z - seen.1) / prm.sigma,
        if wz > 0.0 { (c.z - z) * wz } else { 0.0 },
    ];
    Some((c, r, wz))
}

/// How far pair `i` is from `t`, in standard deviations ([`RefineParams`]); infinite behind the
/// camera.
pub fn refine_residual(t: &Isometry3<f64>, p: &Point3<f64>, seen: (f64, f64), z: f64, prm: &RefineParams) -> f64 {
    whitened(t, p, seen, z, prm).map_or(f64::INFINITY, |(_, r, _)| (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt())
}

/// Refines `t0` (`q ≈ T p`, camera `p`'s points into camera `q`'s frame) by Gauss–Newton over
/// the pairs picked by `idx`, on the reprojection error of `p[i]` against `seen[i]` (where
/// camera `q` saw it: normalised, undistorted image coordinates, the ray `(x, y, 1)`) and on the
/// error of its depth against `depth[i]`, camera `q`'s own estimate (NaN for none), each over
/// its standard deviation. With a rough depth estimate the image term leads: an error in `p`'s
/// depth moves a point along its ray in camera `p`, which for a small motion projects near the
/// same pixel in camera `q`, while a 3D–3D fit takes the depth errors of both frames whole.
/// Huber weights keep a few wrong pairs from pulling. `None` when the system is degenerate or
/// a point is behind the camera.
pub fn refine_reprojection(
    t0: &Isometry3<f64>,
    p: &[Point3<f64>],
    seen: &[(f64, f64)],
    depth: &[f64],
    idx: &[u16],
    prm: &RefineParams,
) -> Option<Isometry3<f64>> {
    let n = p.len().min(seen.len()).min(depth.len());
    if idx.len() < 6 || idx.iter().any(|&i| usize::from(i) >= n) || !(prm.sigma > 0.0 && prm.huber > 0.0) {
        return None;
    }
    let mut t = *t0;
    for _ in 0..prm.iterations {
        let mut h = nalgebra::Matrix6::<f64>::zeros();
        let mut g = nalgebra::Vector6::<f64>::zeros();
        for &i in idx {
            let i = usize::from(i);
            let (c, r, wz) = whitened(&t, &p[i], seen[i], depth[i], prm)?;
            let e = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            let w = if e <= prm.huber { 1.0 } else { prm.huber / e };
            // dc/dξ = [−[c]× | I] for T ← exp(ξ) T; then d(x/z, y/z)/dc over sigma, and dz/dc.
            let mut dc = nalgebra::Matrix3x6::<f64>::zeros();
            dc.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-c.coords.cross_matrix()));
            dc.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
            let iz = 1.0 / c.z;
            let s = 1.0 / prm.sigma;
            let jr = Matrix3::new(
                iz * s,
                0.0,
                -c.x * iz * iz * s, //
                0.0,
                iz * s,
                -c.y * iz * iz * s, //
                0.0,
                0.0,
                wz,
            );
            let j = jr * dc;
            let rv = Vector3::new(r[0], r[1], r[2]);
            h += w * j.transpose() * j;
            g += w * j.transpose() * rv;
        }
        let step = h.cholesky()?.solve(&(-g));
        if !step.iter().all(|v| v.is_finite()) {
            return None;
        }
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(step[0], step[1], step[2]));
        t = Isometry3::from_parts(Translation3::from(Vector3::new(step[3], step[4], step[5])), rotation) * t;
        if step.norm() < 1e-10 {
            break;
        }
    }
    Some(t)
}

/// RANSAC settings, from `[odometry]`.
#[derive(Debug, Clone, Copy)]
pub struct RansacParams {
    /// Fixed part of the inlier threshold in millimetres.
    pub inlier_mm: f64,
    /// Part of the inlier threshold proportional to the point's depth.
    pub inlier_rel: f64,
    /// Iteration cap.
    pub max_iterations: u32,
    /// Probability of drawing at least one outlier-free sample.
    pub confidence: f64,
}

/// A registration and its support.
#[derive(Debug, Clone, Copy)]
pub struct RansacFit {
    /// Maps the first point set onto the second.
    pub transform: Isometry3<f64>,
    /// Inliers of the refined transform.
    pub inliers: usize,
    /// RMS distance of the inliers after the transform, millimetres.
    pub rms_mm: f64,
    /// Iterations run.
    pub iterations: u32,
}

/// RANSAC over Kabsch with preallocated index buffers: no allocation per call once warm.
#[derive(Debug)]
pub struct Ransac {
    inliers: Vec<u16>,
    best: Vec<u16>,
    resid: Vec<f64>,
    rng: u64,
}

impl Ransac {
    /// Buffers for up to `max_points` pairs (at most 65,536).
    pub fn with_capacity(max_points: usize) -> Self {
        let n = max_points.min(usize::from(u16::MAX) + 1);
        Self {
            inliers: Vec::with_capacity(n),
            best: Vec::with_capacity(n),
            resid: Vec::with_capacity(n),
            rng: 0x9e37_79b9_7f4a_7c15,
        }
    }

    /// Seeds the sampler, so that a run is reproducible (for example from the frame number).
    pub fn seed(&mut self, seed: u64) {
        self.rng = seed.wrapping_mul(0x2545_f491_4f6c_dd1d) | 1;
    }

    fn next(&mut self, n: usize) -> usize {
        // xorshift64*
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        ((self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 32) as usize * n) >> 32
    }

    /// Indices of the inliers of the last successful [`Ransac::fit`].
    pub fn inlier_indices(&self) -> &[u16] {
        &self.best
    }

    fn count(&mut self, t: &Isometry3<f64>, p: &[Point3<f64>], q: &[Point3<f64>], prm: &RansacParams) -> f64 {
        self.inliers.clear();
        let mut sq = 0.0;
        for (i, (a, b)) in p.iter().zip(q).enumerate() {
            let thr = prm.inlier_mm + prm.inlier_rel * b.z.abs();
            let e = (t * a - b).norm_squared();
            if e <= thr * thr {
                self.inliers.push(i as u16);
                sq += e;
            }
        }
        sq
    }

    /// Finds `T` with `q ≈ T p` despite outliers. `None` with fewer than `min_inliers` inliers.
    pub fn fit(
        &mut self,
        p: &[Point3<f64>],
        q: &[Point3<f64>],
        prm: &RansacParams,
        min_inliers: usize,
    ) -> Option<RansacFit> {
        let n = p.len().min(q.len()).min(self.inliers.capacity());
        let (p, q) = (&p[..n], &q[..n]);
        self.best.clear();
        if n < 3 || n < min_inliers {
            return None;
        }
        let (best_pose, best_count, it) = self.sample(p, q, prm);
        let mut pose = best_pose?;
        if best_count < min_inliers.max(3) {
            return None;
        }
        pose = self.refine(pose, p, q, prm, min_inliers);
        pose = self.tighten(pose, p, q, min_inliers);
        // Report the support of the final pose under the RANSAC threshold.
        let sq = self.count(&pose, p, q, prm);
        std::mem::swap(&mut self.inliers, &mut self.best);
        let inliers = self.best.len();
        if inliers < min_inliers.max(3) {
            return None;
        }
        Some(RansacFit { transform: pose, inliers, rms_mm: (sq / inliers as f64).sqrt(), iterations: it })
    }

    /// The RANSAC loop over 3-point samples, stopping early once the best support makes more
    /// iterations pointless at `prm.confidence`: the best pose, its inlier count (its inliers in
    /// `self.best`) and the iterations run.
    fn sample(
        &mut self,
        p: &[Point3<f64>],
        q: &[Point3<f64>],
        prm: &RansacParams,
    ) -> (Option<Isometry3<f64>>, usize, u32) {
        let n = p.len();
        let mut best_pose = None;
        let mut best_count = 0usize;
        let mut needed = u64::from(prm.max_iterations);
        let mut it = 0u32;
        let log_fail = (1.0 - prm.confidence).max(1e-12).ln();
        while u64::from(it) < needed && it < prm.max_iterations {
            it += 1;
            let a = self.next(n);
            let mut b = self.next(n);
            let mut c = self.next(n);
            if b == a {
                b = (b + 1) % n;
            }
            while c == a || c == b {
                c = (c + 1) % n;
            }
            let sample = [a as u16, b as u16, c as u16];
            // A thin triangle gives an ill-conditioned rotation; skip it.
            let (pa, pb, pc) = (p[a], p[b], p[c]);
            let area = (pb - pa).cross(&(pc - pa)).norm();
            let span = (pb - pa).norm_squared().max((pc - pa).norm_squared());
            if !(area > 0.05 * span) {
                continue;
            }
            let Some(t) = kabsch(p, q, Some(&sample)) else { continue };
            self.count(&t, p, q, prm);
            if self.inliers.len() > best_count {
                best_count = self.inliers.len();
                best_pose = Some(t);
                std::mem::swap(&mut self.inliers, &mut self.best);
                let w = best_count as f64 / n as f64;
                let denom = (1.0 - w * w * w).max(1e-12).ln();
                needed = if denom < 0.0 { (log_fail / denom).ceil().max(1.0) as u64 } else { 1 };
            }
        }
        (best_pose, best_count, it)
    }

    /// Least squares on the inliers (always better than the 3-point sample), then the inliers
    /// of the refined pose, until the set stops changing.
    fn refine(
        &mut self,
        mut pose: Isometry3<f64>,
        p: &[Point3<f64>],
        q: &[Point3<f64>],
        prm: &RansacParams,
        min_inliers: usize,
    ) -> Isometry3<f64> {
        for _ in 0..4 {
            let Some(refined) = kabsch(p, q, Some(&self.best)) else { break };
            pose = refined;
            self.count(&pose, p, q, prm);
            if self.inliers.len() < min_inliers.max(3) {
                break;
            }
            let same = self.inliers == self.best;
            std::mem::swap(&mut self.inliers, &mut self.best);
            if same {
                break;
            }
        }
        pose
    }

    /// Refits on the inliers within three times their median residual (at least 0.05 mm).
    /// Wrong matches that happen to fall inside the RANSAC threshold (repeated texture such as
    /// a staple cartridge) would otherwise pull the fit.
    fn tighten(
        &mut self,
        mut pose: Isometry3<f64>,
        p: &[Point3<f64>],
        q: &[Point3<f64>],
        min_inliers: usize,
    ) -> Isometry3<f64> {
        for _ in 0..2 {
            self.resid.clear();
            for &i in &self.best {
                let i = usize::from(i);
                self.resid.push((pose * p[i] - q[i]).norm());
            }
            if self.resid.is_empty() {
                break;
            }
            let mid = self.resid.len() / 2;
            let median = *self.resid.select_nth_unstable_by(mid, f64::total_cmp).1;
            let cut = (3.0 * median).max(0.05);
            self.inliers.clear();
            for &i in &self.best {
                let k = usize::from(i);
                if (pose * p[k] - q[k]).norm() <= cut {
                    self.inliers.push(i);
                }
            }
            if self.inliers.len() < min_inliers.max(3) || self.inliers.len() == self.best.len() {
                break;
            }
            let Some(t) = kabsch(p, q, Some(&self.inliers)) else { break };
            pose = t;
        }
        pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn known() -> Isometry3<f64> {
        Isometry3::new(Vector3::new(3.0, -1.5, 7.0), Vector3::new(0.2, -0.35, 0.5))
    }

    fn cloud(n: usize) -> Vec<Point3<f64>> {
        // A deterministic, non-planar spread of points 30 to 80 mm in front of the camera.
        (0..n)
            .map(|i| {
                let f = i as f64;
                Point3::new((f * 0.618).sin() * 20.0, (f * 1.303).cos() * 15.0, 55.0 + (f * 0.77).sin() * 25.0)
            })
            .collect()
    }

    fn close(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
        let d = a.inverse() * b;
        d.translation.vector.norm() < tol && d.rotation.angle() < tol
    }

    #[test]
    fn kabsch_recovers_a_known_transform_from_noiseless_points() {
        let t = known();
        let p = cloud(40);
        let q: Vec<_> = p.iter().map(|x| t * x).collect();
        let est = kabsch(&p, &q, None).expect("a fit");
        assert!(close(&est, &t, 1e-9), "{est} vs {t}");
    }

    #[test]
    fn kabsch_returns_a_rotation_not_a_reflection() {
        // A mirrored target: the best orthogonal map is a reflection; Kabsch must return the
        // closest proper rotation instead (determinant +1).
        let p = cloud(30);
        let q: Vec<_> = p.iter().map(|x| Point3::new(-x.x, x.y, x.z)).collect();
        let est = kabsch(&p, &q, None).expect("a fit");
        let r = est.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
        // Planar points mirrored through their own plane: here the reflection fix recovers the
        // exact rigid motion.
        let flat: Vec<_> = (0..20).map(|i| Point3::new(f64::from(i % 5) * 4.0, f64::from(i / 5) * 3.0, 50.0)).collect();
        let t = known();
        let moved: Vec<_> = flat.iter().map(|x| t * x).collect();
        let est = kabsch(&flat, &moved, None).expect("a planar fit");
        assert!(close(&est, &t, 1e-9), "planar: {est} vs {t}");
    }

    #[test]
    fn degenerate_points_give_none_not_nan() {
        let line: Vec<_> = (0..10).map(|i| Point3::new(f64::from(i), 2.0 * f64::from(i), 50.0)).collect();
        assert!(kabsch(&line, &line, None).is_none());
        let same = vec![Point3::new(1.0, 1.0, 1.0); 5];
        assert!(kabsch(&same, &same, None).is_none());
        let nan = vec![Point3::new(f64::NAN, 0.0, 1.0); 5];
        assert!(kabsch(&nan, &nan, None).is_none());
    }

    #[test]
    fn ransac_recovers_the_transform_with_half_the_matches_wrong() {
        let t = known();
        let p = cloud(200);
        let mut q: Vec<_> = p.iter().map(|x| t * x).collect();
        // Every other target replaced by an unrelated point.
        for (i, qi) in q.iter_mut().enumerate().filter(|(i, _)| i % 2 == 1) {
            let f = i as f64;
            *qi = Point3::new((f * 2.1).cos() * 30.0, (f * 0.9).sin() * 30.0, 40.0 + (f * 1.7).cos() * 30.0);
        }
        let prm = RansacParams { inlier_mm: 0.1, inlier_rel: 0.0, max_iterations: 500, confidence: 0.999 };
        let mut r = Ransac::with_capacity(256);
        r.seed(1);
        let fit = r.fit(&p, &q, &prm, 10).expect("a fit");
        assert!(close(&fit.transform, &t, 1e-6), "{} vs {t}", fit.transform);
        assert_eq!(fit.inliers, 100);
        assert!(r.inlier_indices().iter().all(|&i| i % 2 == 0));
        assert!(fit.iterations < 500, "the adaptive count should stop early: {}", fit.iterations);
    }

    #[test]
    fn the_spread_ratio_recovers_the_scale_of_one_side() {
        let p = cloud(40);
        let t = known();
        // The second view's depths known only at 0.8 of their true scale.
        let q: Vec<Point3<f64>> = p.iter().map(|x| Point3::from((t * x).coords * 0.8)).collect();
        let idx: Vec<u16> = (0..40).collect();
        let r = spread_ratio(&p, &q, &idx).expect("ratio");
        assert!((r - 1.25).abs() < 1e-9, "{r}");
        // Rescaled, the rigid fit is exact again.
        let fixed: Vec<Point3<f64>> = q.iter().map(|x| Point3::from(x.coords * r)).collect();
        assert!(close(&kabsch(&p, &fixed, None).expect("fit"), &t, 1e-9));
        // Too few pairs, one point repeated, an index out of range: none.
        assert!(spread_ratio(&p, &q, &idx[..2]).is_none());
        assert!(spread_ratio(&p, &vec![q[0]; 40], &idx).is_none());
        assert!(spread_ratio(&p, &q, &[0, 1, 99]).is_none());
    }

    fn refine_params(depth_rel: f64) -> RefineParams {
        RefineParams { sigma: 0.002, depth_mm: 0.0, depth_rel, huber: 2.0, iterations: 20 }
    }

    #[test]
    fn reprojection_refinement_is_unmoved_by_depth_errors_that_move_kabsch() {
        let p = cloud(60);
        let t = known();
        // Where camera q sees each point (exact), and its own depth with a 10 % error per
        // point: the 3D–3D fit is pulled off; the refinement from there, weighing the depth by
        // its error, comes back close, and without the depth term exactly.
        let seen: Vec<(f64, f64)> = p.iter().map(|x| t * x).map(|c| (c.x / c.z, c.y / c.z)).collect();
        let noisy: Vec<Point3<f64>> = p
            .iter()
            .enumerate()
            .map(|(i, x)| Point3::from((t * x).coords * (1.0 + 0.1 * (i as f64 * 2.17).sin())))
            .collect();
        let z: Vec<f64> = noisy.iter().map(|q| q.z).collect();
        let rough = kabsch(&p, &noisy, None).expect("fit");
        assert!(!close(&rough, &t, 1e-2), "the noisy depth should move the 3D fit");
        let idx: Vec<u16> = (0..60).collect();
        let weighed = refine_reprojection(&rough, &p, &seen, &z, &idx, &refine_params(0.1)).expect("refined");
        assert!(close(&weighed, &t, 0.05), "{weighed:?}");
        let none = vec![f64::NAN; 60];
        let fine = refine_reprojection(&rough, &p, &seen, &none, &idx, &refine_params(0.1)).expect("refined");
        assert!(close(&fine, &t, 1e-6), "{fine:?}");
        assert!(refine_residual(&fine, &p[0], seen[0], f64::NAN, &refine_params(0.1)) < 1e-6);
        // A few wrong observations barely move it (Huber); too few points or a point behind the
        // camera give none.
        let mut wrong = seen.clone();
        for w in wrong.iter_mut().take(3) {
            w.0 += 0.2;
        }
        let robust = refine_reprojection(&rough, &p, &wrong, &none, &idx, &refine_params(0.1)).expect("refined");
        assert!(close(&robust, &t, 0.05), "{robust:?}");
        assert!(refine_reprojection(&rough, &p, &seen, &none, &idx[..5], &refine_params(0.1)).is_none());
        let behind = Isometry3::translation(0.0, 0.0, -500.0) * t;
        assert!(refine_reprojection(&behind, &p, &seen, &none, &idx, &refine_params(0.1)).is_none());
    }

    #[test]
    fn an_exact_depth_holds_the_motion_along_the_view_axis() {
        // Points in a narrow cone straight ahead, seen with pixel noise: the image alone barely
        // measures a push along the axis; the exact depth, weighed as exact, does.
        let p: Vec<Point3<f64>> = (0..50)
            .map(|i| {
                let f = i as f64;
                Point3::new((f * 0.618).sin() * 4.0, (f * 1.303).cos() * 3.0, 60.0 + (f * 0.77).sin() * 2.0)
            })
            .collect();
        let t = Isometry3::translation(0.0, 0.0, -6.0);
        let q: Vec<Point3<f64>> = p.iter().map(|x| t * x).collect();
        let seen: Vec<(f64, f64)> = q
            .iter()
            .enumerate()
            .map(|(i, c)| (c.x / c.z + 0.002 * (i as f64 * 3.1).sin(), c.y / c.z + 0.002 * (i as f64 * 1.7).cos()))
            .collect();
        let z: Vec<f64> = q.iter().map(|c| c.z).collect();
        let idx: Vec<u16> = (0..50).collect();
        let exact = RefineParams { depth_mm: 0.05, depth_rel: 0.0, ..refine_params(0.0) };
        let held = refine_reprojection(&Isometry3::identity(), &p, &seen, &z, &idx, &exact).expect("refined");
        let free =
            refine_reprojection(&Isometry3::identity(), &p, &seen, &vec![f64::NAN; 50], &idx, &exact).expect("refined");
        let err = |a: &Isometry3<f64>| (a.translation.vector - t.translation.vector).norm();
        assert!(err(&held) < 0.1, "with the depth: {held:?}");
        assert!(err(&free) > 3.0 * err(&held), "without: {free:?}, with: {held:?}");
    }

    #[test]
    fn ransac_without_support_gives_none() {
        let p = cloud(50);
        let q: Vec<_> =
            (0..50).map(|i| Point3::new(f64::from(i) * 7.3 % 40.0, f64::from(i) * 3.1 % 20.0, 60.0)).collect();
        let prm = RansacParams { inlier_mm: 0.1, inlier_rel: 0.0, max_iterations: 200, confidence: 0.999 };
        let mut r = Ransac::with_capacity(64);
        assert!(r.fit(&p, &q, &prm, 12).is_none());
    }
}
