//! Named, seeded camera motion profiles: smooth functions of time, so any frame's pose is known
//! exactly and the same seed always gives the same path.

use config::MotionProfile;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::f64::consts::TAU;

/// A camera path: `world_from_camera` at any time.
#[derive(Debug, Clone)]
pub struct Motion {
    profile: MotionProfile,
    phase: [f64; 8],
}

/// Where the scope rests: off the cavity's centre, so that it sees the wall obliquely as a
/// laparoscope does, z up.
pub(crate) const REST_EYE: [f64; 3] = [22.0, 24.0, 0.0];
/// Heading of the scope at rest (about world z, from +x), degrees.
pub(crate) const REST_YAW_DEG: f64 = -32.0;

/// World azimuth (radians, about z from +x, seen from the cavity's centre) of the wall point the
/// scope looks at from its rest pose, about 80 mm ahead.
pub(crate) fn view_azimuth() -> f64 {
    let (f0, _) = heading(REST_YAW_DEG.to_radians(), 0.0);
    let p = Vector3::from(REST_EYE) + f0 * 80.0;
    p.y.atan2(p.x)
}

/// Forward and right unit vectors of a scope heading `yaw` and pitched `pitch` (radians).
pub(crate) fn heading(yaw: f64, pitch: f64) -> (Vector3<f64>, Vector3<f64>) {
    let forward = Vector3::new(yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin());
    let right = forward.cross(&Vector3::z()).normalize();
    (forward, right)
}

impl Motion {
    /// The path of `profile` for `seed`.
    pub fn new(profile: MotionProfile, seed: u64) -> Self {
        let s = crate::noise::hash((seed ^ (seed >> 32)) as u32 ^ 0x6d6f_7469);
        let phase =
            std::array::from_fn(|k| f64::from(crate::noise::hash(s ^ (k as u32 * 0x9e37)) >> 8) / 16_777_216.0 * TAU);
        Self { profile, phase }
    }

    /// The profile.
    pub fn profile(&self) -> MotionProfile {
        self.profile
    }

    /// `world_from_camera` at time `t` seconds (OpenCV camera axes: x right, y down, z forward).
    pub fn pose(&self, t: f64) -> Isometry3<f64> {
        let p = &self.phase;
        let sin = |amp: f64, period: f64, k: usize| amp * (TAU * t / period + p[k]).sin();
        // Offsets: eye (mm) and yaw, pitch, roll (degrees).
        let (eye, ypr) = match self.profile {
            MotionProfile::SlowSurvey => (
                [sin(3.0, 17.0, 0), sin(5.0, 23.0, 1), sin(3.5, 19.0, 2)],
                [sin(11.0, 21.0, 3), sin(6.0, 27.0, 4), sin(4.0, 31.0, 5)],
            ),
            MotionProfile::FastPan => (
                [sin(1.5, 7.0, 0), sin(6.0, 3.2, 1), sin(2.0, 5.0, 2)],
                [sin(16.0, 3.2, 1), sin(4.0, 4.1, 4), sin(3.0, 6.0, 5)],
            ),
            MotionProfile::PushIn => {
                let advance = 22.0 * (0.5 - 0.5 * (TAU * t / 9.0).cos());
                (
                    [advance + sin(0.8, 5.0, 0), sin(1.5, 7.0, 1), sin(1.2, 6.0, 2)],
                    [sin(3.0, 11.0, 3), sin(2.0, 13.0, 4), sin(2.0, 17.0, 5)],
                )
            }
            MotionProfile::Tremor => {
                // Physiological tremor at 8 to 12 Hz on top of a slow drift.
                let trem = |amp: f64, k: usize| {
                    amp * ((TAU * 8.3 * t + p[k]).sin() * 0.5
                        + (TAU * 9.7 * t + p[(k + 3) % 8]).sin() * 0.3
                        + (TAU * 11.4 * t + p[(k + 5) % 8]).sin() * 0.2)
                };
                (
                    [sin(0.8, 13.0, 0) + trem(0.25, 1), sin(1.0, 17.0, 2) + trem(0.25, 3), trem(0.25, 4)],
                    [sin(1.0, 19.0, 5) + trem(0.3, 6), trem(0.3, 7), trem(0.2, 0)],
                )
            }
        };
        let yaw = (REST_YAW_DEG + ypr[0]).to_radians();
        let (pitch, roll) = (ypr[1].to_radians(), ypr[2].to_radians());
        let (f0, r0) = heading(REST_YAW_DEG.to_radians(), 0.0);
        // Eye offsets are along the rest heading: forward, right, up.
        let eye = Vector3::from(REST_EYE) + f0 * eye[0] + r0 * eye[1] + Vector3::z() * eye[2];
        let (forward, right) = heading(yaw, pitch);
        let down = forward.cross(&right);
        let basis = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
        let rolled =
            UnitQuaternion::from_rotation_matrix(&basis) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        Isometry3::from_parts(Translation3::from(eye), rolled)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_are_proper_and_profiles_differ() {
        let mut speeds = Vec::new();
        for profile in MotionProfile::ALL {
            let m = Motion::new(profile, 3);
            let mut travel = 0.0;
            for k in 0..300 {
                let (a, b) = (m.pose(k as f64 / 30.0), m.pose((k + 1) as f64 / 30.0));
                let r = a.rotation.to_rotation_matrix();
                assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
                travel += (b.rotation.angle_to(&a.rotation)).to_degrees();
            }
            speeds.push((profile, travel / 10.0));
        }
        let deg_s = |p| speeds.iter().find(|(q, _)| *q == p).map(|s| s.1).unwrap_or(0.0);
        assert!(deg_s(MotionProfile::FastPan) > 3.0 * deg_s(MotionProfile::SlowSurvey), "{speeds:?}");
        assert!(deg_s(MotionProfile::Tremor) > 0.0);
    }

    #[test]
    fn camera_looks_towards_plus_x_wall() {
        let m = Motion::new(MotionProfile::SlowSurvey, 0);
        let z_cam = m.pose(0.0).rotation * Vector3::z();
        assert!(z_cam.x > 0.6, "{z_cam:?}");
    }
}
