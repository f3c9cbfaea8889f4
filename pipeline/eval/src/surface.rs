//! Surface reconstruction metrics (as in Knapitsch et al., "Tanks and Temples", 2017): the
//! distances from a reconstruction's surface samples to a reference point set and back.
//!
//! - accuracy: mean distance from the mesh to the reference;
//! - completeness: mean distance from the reference to the mesh;
//! - Chamfer distance: their mean;
//! - precision / recall at τ: fractions of mesh samples / reference points within τ; F-score
//!   their harmonic mean.
//!
//! The mesh is sampled on its triangles (not only its vertices), at a spacing finer than
//! the smallest τ, so a perfect mesh of coarse triangles still scores a perfect recall.

use endo_map::Mesh;
use nalgebra::{Point3, Vector3};

/// A static k-d tree over points for exact nearest-neighbour queries, stored implicitly: the
/// points are reordered so that every range's middle element splits it on one axis.
pub struct PointIndex {
    points: Vec<Point3<f32>>,
}

/// Ranges at most this long are searched by brute force.
const LEAF: usize = 8;

impl PointIndex {
    /// Indexes `points` (non-finite points are dropped).
    pub fn new(mut points: Vec<Point3<f32>>) -> Self {
        points.retain(|p| p.coords.iter().all(|v| v.is_finite()));
        Self::build(&mut points, 0);
        Self { points }
    }

    fn build(pts: &mut [Point3<f32>], axis: usize) {
        if pts.len() <= LEAF {
            return;
        }
        let mid = pts.len() / 2;
        pts.select_nth_unstable_by(mid, |a, b| a[axis].total_cmp(&b[axis]));
        let (lo, hi) = pts.split_at_mut(mid);
        Self::build(lo, (axis + 1) % 3);
        Self::build(&mut hi[1..], (axis + 1) % 3);
    }

    /// Points indexed.
    pub fn len(&self) -> usize {
        self.points.len()
    }
    /// True when no point is indexed.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Distance from `q` to the nearest point, or `max` when none is nearer.
    pub fn nearest(&self, q: &Point3<f32>, max: f32) -> f32 {
        let mut best = max * max;
        Self::search(&self.points, 0, q, &mut best);
        best.sqrt()
    }

    fn search(pts: &[Point3<f32>], axis: usize, q: &Point3<f32>, best: &mut f32) {
        if pts.len() <= LEAF {
            for p in pts {
                let d = (p - q).norm_squared();
                if d < *best {
                    *best = d;
                }
            }
            return;
        }
        let mid = pts.len() / 2;
        let p = &pts[mid];
        let d = (p - q).norm_squared();
        if d < *best {
            *best = d;
        }
        let delta = q[axis] - p[axis];
        let (near, far) = if delta < 0.0 { (&pts[..mid], &pts[mid + 1..]) } else { (&pts[mid + 1..], &pts[..mid]) };
        let next = (axis + 1) % 3;
        Self::search(near, next, q, best);
        if delta * delta < *best {
            Self::search(far, next, q, best);
        }
    }
}

/// How many points [`sample_surface`] gives for `mesh` at `spacing`, computed without making
/// them (infinite for a mesh with non-finite coordinates), so that a caller can refuse a mesh
/// whose sampling would not fit in memory before it starts.
pub fn sample_count(mesh: &Mesh, spacing: f32) -> f64 {
    let mut total = mesh.positions.len() as f64;
    for t in mesh.indices.chunks_exact(3) {
        let p = |i: u32| Vector3::from(mesh.positions[i as usize]);
        let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
        let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
        let n = f64::from((longest / spacing).ceil().max(1.0));
        if !n.is_finite() {
            return f64::INFINITY;
        }
        // The barycentric grid of side n without its three corners.
        total += (n + 1.0) * (n + 2.0) / 2.0 - 3.0;
    }
    total
}

/// Points on the mesh's triangles, about `spacing` millimetres apart (vertices included).
pub fn sample_surface(mesh: &Mesh, spacing: f32) -> Vec<Point3<f32>> {
    let mut out: Vec<Point3<f32>> = mesh.positions.iter().map(|p| Point3::from(*p)).collect();
    for t in mesh.indices.chunks_exact(3) {
        let p = |i: u32| Vector3::from(mesh.positions[i as usize]);
        let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
        let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
        let n = (longest / spacing).ceil().max(1.0) as usize;
        // Interior points of the triangle's barycentric grid.
        for i in 0..=n {
            for j in 0..=(n - i) {
                let k = n - i - j;
                if i == n || j == n || k == n {
                    continue;
                }
                let (u, v, w) = (i as f32 / n as f32, j as f32 / n as f32, k as f32 / n as f32);
                out.push(Point3::from(a * u + b * v + c * w));
            }
        }
    }
    out
}

/// The figures of a reconstruction against a reference.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct SurfaceErrors {
    /// Mesh samples compared.
    pub mesh_samples: usize,
    /// Reference points compared.
    pub reference_points: usize,
    /// Mean distance mesh → reference, mm.
    pub accuracy_mm: f64,
    /// Mean distance reference → mesh, mm.
    pub completeness_mm: f64,
    /// (accuracy + completeness) / 2, mm.
    pub chamfer_mm: f64,
    /// Mesh samples within 1 mm of the reference.
    pub precision_1mm: f64,
    /// Reference points within 1 mm of the mesh.
    pub recall_1mm: f64,
    /// F-score at 1 mm.
    pub fscore_1mm: f64,
    /// Mesh samples within 2 mm.
    pub precision_2mm: f64,
    /// Reference points within 2 mm.
    pub recall_2mm: f64,
    /// F-score at 2 mm.
    pub fscore_2mm: f64,
}

/// Distances beyond this are counted as this (they only enter the means).
pub const MAX_DISTANCE_MM: f32 = 50.0;

/// Compares mesh samples with reference points (both in the same frame, millimetres).
pub fn surface_errors(mesh_samples: &[Point3<f32>], reference: &[Point3<f32>]) -> SurfaceErrors {
    if mesh_samples.is_empty() || reference.is_empty() {
        return SurfaceErrors {
            mesh_samples: mesh_samples.len(),
            reference_points: reference.len(),
            ..Default::default()
        };
    }
    let ref_grid = PointIndex::new(reference.to_vec());
    let mesh_grid = PointIndex::new(mesh_samples.to_vec());
    let dist = |grid: &PointIndex, pts: &[Point3<f32>]| -> (f64, f64, f64) {
        let (mut sum, mut in1, mut in2) = (0.0f64, 0usize, 0usize);
        for p in pts {
            let d = grid.nearest(p, MAX_DISTANCE_MM);
            sum += f64::from(d);
            in1 += usize::from(d <= 1.0);
            in2 += usize::from(d <= 2.0);
        }
        let n = pts.len() as f64;
        (sum / n, in1 as f64 / n, in2 as f64 / n)
    };
    let (acc, p1, p2) = dist(&ref_grid, mesh_samples);
    let (comp, r1, r2) = dist(&mesh_grid, reference);
    let f = |p: f64, r: f64| {
        if p + r > 0.0 { 2.0 * p * r / (p + r) } else { 0.0 }
    };
    SurfaceErrors {
        mesh_samples: mesh_samples.len(),
        reference_points: reference.len(),
        accuracy_mm: acc,
        completeness_mm: comp,
        chamfer_mm: 0.5 * (acc + comp),
        precision_1mm: p1,
        recall_1mm: r1,
        fscore_1mm: f(p1, r1),
        precision_2mm: p2,
        recall_2mm: r2,
        fscore_2mm: f(p2, r2),
    }
}

/// Appends the true surface a simulated frame saw: its ground-truth depth within
/// `min_mm..=max_mm` inside the optics' circle, every `step`-th pixel, lifted with the true
/// pose into the simulator's world. Nothing is added for a frame without ground truth.
pub fn truth_surface(
    frame: &endo_core::frame::Frame,
    min_mm: f32,
    max_mm: f32,
    step: usize,
    out: &mut Vec<Point3<f32>>,
) {
    let t = &frame.truth;
    if !t.valid {
        return;
    }
    let k = &t.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let c = frame.crop;
    let (ccx, ccy, r) = (c.cx + c.x0 as f32, c.cy + c.y0 as f32, c.radius);
    let pose = t.world_from_camera.cast::<f32>();
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
    let camera = endo_core::camera::CameraModel::from_intrinsics(k);
    for y in (0..h).step_by(step.max(1)) {
        for x in (0..w).step_by(step.max(1)) {
            let d = t.depth_mm.get(y * w + x).copied().unwrap_or(0.0);
            if !(d >= min_mm && d <= max_mm) {
                continue;
            }
            let (u, v) = (x as f32, y as f32);
            if r > 0.0 && (u - ccx).powi(2) + (v - ccy).powi(2) > r * r {
                continue;
            }
            let p = if camera.is_distorted() {
                camera.lift(f64::from(u), f64::from(v), f64::from(d)).cast::<f32>()
            } else {
                Point3::new((u - cx) / fx * d, (v - cy) / fy * d, d)
            };
            out.push(pose * p);
        }
    }
}

/// The rigid transform that best maps estimated camera poses onto true ones
/// (`T_true_world ← T_estimated_world`), from each pose's centre and the tips of its axes
/// `reach_mm` long (so orientations count, and a straight camera path still fixes the
/// rotation about itself). Falls back to the first pair's relative pose.
pub fn align_poses(
    pairs: &[(nalgebra::Isometry3<f64>, nalgebra::Isometry3<f64>)],
    reach_mm: f64,
) -> nalgebra::Isometry3<f64> {
    use nalgebra::Vector3 as V;
    let tips = [V::zeros(), V::x() * reach_mm, V::y() * reach_mm, V::z() * reach_mm];
    let mut est = Vec::with_capacity(pairs.len() * 4);
    let mut tru = Vec::with_capacity(pairs.len() * 4);
    for (e, t) in pairs {
        for tip in &tips {
            est.push(e * Point3::from(*tip));
            tru.push(t * Point3::from(*tip));
        }
    }
    endo_odometry::kabsch::kabsch(&est, &tru, None)
        .or_else(|| pairs.first().map(|(e, t)| t * e.inverse()))
        .unwrap_or_else(nalgebra::Isometry3::identity)
}

/// Keeps one point per cube of side `cell` (the first), for an even density.
pub fn thin(points: &[Point3<f32>], cell: f32) -> Vec<Point3<f32>> {
    let mut seen = std::collections::HashSet::with_capacity(points.len() / 4);
    points
        .iter()
        .filter(|p| {
            seen.insert([(p.x / cell).floor() as i32, (p.y / cell).floor() as i32, (p.z / cell).floor() as i32])
        })
        .copied()
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn sample_count_is_the_number_of_samples() {
        let mesh = Mesh {
            positions: vec![[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 2.0, 0.0], [3.0, 2.0, 1.0]],
            normals: vec![[0.0, 0.0, 1.0]; 4],
            colours: vec![[0; 3]; 4],
            indices: vec![0, 1, 2, 1, 3, 2],
            texture: None,
        };
        for spacing in [0.25, 0.5, 1.0, 7.0] {
            assert_eq!(sample_count(&mesh, spacing), super::sample_surface(&mesh, spacing).len() as f64, "{spacing}");
        }
        let mut huge = mesh.clone();
        huge.positions[1] = [f32::MAX, 0.0, 0.0];
        assert!(sample_count(&huge, 0.25) > 1e30);
    }

    use super::*;

    #[test]
    fn nearest_matches_brute_force() {
        let mut pts = Vec::new();
        let mut s = 1u32;
        let mut rnd = || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / 16_777_216.0 * 20.0 - 10.0
        };
        for _ in 0..500 {
            pts.push(Point3::new(rnd(), rnd(), rnd()));
        }
        let grid = PointIndex::new(pts.clone());
        for _ in 0..200 {
            let q = Point3::new(rnd(), rnd(), rnd());
            let brute = pts.iter().map(|p| (p - q).norm()).fold(f32::INFINITY, f32::min);
            assert!((grid.nearest(&q, 100.0) - brute).abs() < 1e-5);
        }
    }

    #[test]
    fn identical_sets_score_perfectly_and_a_shift_is_measured() {
        let pts: Vec<Point3<f32>> =
            (0..40).flat_map(|i| (0..40).map(move |j| Point3::new(i as f32 * 0.2, j as f32 * 0.2, 0.0))).collect();
        let e = surface_errors(&pts, &pts);
        assert_eq!(e.fscore_1mm, 1.0);
        assert!(e.chamfer_mm < 1e-9);
        let shifted: Vec<Point3<f32>> = pts.iter().map(|p| p + Vector3::new(0.0, 0.0, 1.5)).collect();
        let e = surface_errors(&shifted, &pts);
        assert!((e.accuracy_mm - 1.5).abs() < 1e-4, "{e:?}");
        assert_eq!(e.fscore_1mm, 0.0);
        assert_eq!(e.fscore_2mm, 1.0);
    }
}
