//! The camera model: pinhole intrinsics with OpenCV's radial-tangential (Brown–Conrady)
//! distortion, point undistortion and lifting of a pixel with depth to 3D.

use crate::frame::Intrinsics;
use nalgebra::{Point2, Point3};

/// Intrinsics and distortion coefficients in pixels of the raw frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    /// Focal lengths and principal point.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`, OpenCV order; all zero for an ideal lens.
    pub distortion: [f64; 5],
}

impl CameraModel {
    /// The camera a source reports with its frames (`intrinsics = "source"`), lens distortion
    /// included.
    pub fn from_intrinsics(k: &Intrinsics) -> Self {
        Self { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy, distortion: k.distortion }
    }

    /// The camera of `[camera]` in the config (`intrinsics = "config"`).
    pub fn from_config(c: &config::CameraConfig) -> Self {
        Self { fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy, distortion: [c.k1, c.k2, c.p1, c.p2, c.k3] }
    }

    /// True when any distortion coefficient is non-zero.
    pub fn is_distorted(&self) -> bool {
        self.distortion.iter().any(|&d| d != 0.0)
    }

    /// Applies the distortion to normalised image coordinates.
    pub fn distort_normalised(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// The pixel where the ray through normalised coordinates `(x, y)` is seen.
    pub fn project_normalised(&self, x: f64, y: f64) -> Point2<f64> {
        let (xd, yd) = self.distort_normalised(x, y);
        Point2::new(self.fx * xd + self.cx, self.fy * yd + self.cy)
    }

    /// Normalised, undistorted coordinates of pixel `(u, v)`: the ray `(x, y, 1)`.
    ///
    /// Inverts the distortion by fixed-point iteration (as OpenCV's `undistortPoints`), with a
    /// convergence test; for an ideal lens it is exact in one step.
    pub fn undistort(&self, u: f64, v: f64) -> (f64, f64) {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        if !self.is_distorted() {
            return (xd, yd);
        }
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            let (nx, ny) = ((xd - dx) / radial, (yd - dy) / radial);
            let step = (nx - x).abs() + (ny - y).abs();
            (x, y) = (nx, ny);
            if step < 1e-12 {
                break;
            }
        }
        (x, y)
    }

    /// The 3D point in the camera frame seen at pixel `(u, v)` at z-depth `z` (millimetres).
    pub fn lift(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        let (x, y) = self.undistort(u, v);
        Point3::new(x * z, y * z, z)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scope() -> CameraModel {
        CameraModel { fx: 500.0, fy: 505.0, cx: 320.0, cy: 240.0, distortion: [-0.3, 0.1, 0.001, -0.002, 0.0] }
    }

    #[test]
    fn undistortion_inverts_distortion_across_the_image() {
        let c = scope();
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.6, 0.45)] {
            let p = c.project_normalised(x, y);
            let (ux, uy) = c.undistort(p.x, p.y);
            assert!((ux - x).abs() < 1e-9 && (uy - y).abs() < 1e-9, "({x}, {y}) came back as ({ux}, {uy})");
        }
    }

    #[test]
    fn distortion_moves_the_image_corners_and_not_the_centre() {
        let c = scope();
        let centre = c.project_normalised(0.0, 0.0);
        assert_eq!((centre.x, centre.y), (320.0, 240.0));
        let ideal = CameraModel { distortion: [0.0; 5], ..c };
        let d = c.project_normalised(0.6, 0.45) - ideal.project_normalised(0.6, 0.45);
        assert!(d.norm() > 10.0, "barrel distortion should pull the corner in by many pixels: {d}");
    }

    #[test]
    fn lifting_a_pixel_gives_a_point_that_projects_back_onto_it() {
        let c = scope();
        let p = c.lift(100.0, 400.0, 42.0);
        assert!((p.z - 42.0).abs() < 1e-12);
        let back = c.project_normalised(p.x / p.z, p.y / p.z);
        assert!((back.x - 100.0).abs() < 1e-6 && (back.y - 400.0).abs() < 1e-6);
    }
}
