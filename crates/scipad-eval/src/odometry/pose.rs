//! Rigid poses (3x4, KITTI's layout) and the few 3x3 operations the metrics need, in f64.

use serde::{Deserialize, Serialize};

/// A row-major 3x3 matrix.
pub type Mat3 = [[f64; 3]; 3];
/// A 3-vector.
pub type Vec3 = [f64; 3];

/// The 3x3 identity.
pub const IDENTITY3: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// A camera-to-world pose `[R | t]` as one line of a KITTI pose file holds it: a point `x`
/// in the camera frame is `R x + t` in the world frame, and `t` is the camera position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub rotation: Mat3,
    pub translation: Vec3,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// The identity pose.
    pub const IDENTITY: Pose = Pose {
        rotation: IDENTITY3,
        translation: [0.0; 3],
    };

    pub fn new(rotation: Mat3, translation: Vec3) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// A pure translation.
    pub fn from_translation(translation: Vec3) -> Self {
        Self::new(IDENTITY3, translation)
    }

    /// From the 12 numbers of a KITTI line: the 3x4 matrix `[R | t]`, row-major.
    pub fn from_row_major_3x4(m: &[f64; 12]) -> Self {
        let mut rotation = [[0.0; 3]; 3];
        let mut translation = [0.0; 3];
        for r in 0..3 {
            for c in 0..3 {
                rotation[r][c] = m[r * 4 + c];
            }
            translation[r] = m[r * 4 + 3];
        }
        Self::new(rotation, translation)
    }

    /// The 12 numbers of a KITTI line.
    pub fn to_row_major_3x4(&self) -> [f64; 12] {
        let mut m = [0.0; 12];
        for r in 0..3 {
            for c in 0..3 {
                m[r * 4 + c] = self.rotation[r][c];
            }
            m[r * 4 + 3] = self.translation[r];
        }
        m
    }

    /// The camera position (the translation column).
    pub fn position(&self) -> Vec3 {
        self.translation
    }

    /// `self · other` as 4x4 homogeneous matrices.
    pub fn compose(&self, other: &Pose) -> Pose {
        let t = add(
            mat_vec(&self.rotation, &other.translation),
            self.translation,
        );
        Pose::new(mat_mul(&self.rotation, &other.rotation), t)
    }

    /// The inverse of `[R | t]` as a 4x4 matrix, `[R⁻¹ | −R⁻¹ t]`, with `R⁻¹` the true
    /// inverse, as `np.linalg.inv` and the devkit's `Matrix::inv` compute it (KITTI's
    /// ground-truth rotations are orthonormal only to about 1e-7, so `Rᵀ` would differ at
    /// that level). Falls back to `Rᵀ` for a singular `R`.
    pub fn inverse(&self) -> Pose {
        let ri = inverse3(&self.rotation).unwrap_or_else(|| transpose(&self.rotation));
        let t = mat_vec(&ri, &self.translation);
        Pose::new(ri, [-t[0], -t[1], -t[2]])
    }

    /// `self⁻¹ · other`: `other` expressed in the frame of `self`.
    pub fn relative_to(&self, other: &Pose) -> Pose {
        self.inverse().compose(other)
    }

    /// The rotation angle of the rotation part, radians in `[0, π]`.
    pub fn rotation_angle(&self) -> f64 {
        rotation_angle(&self.rotation)
    }

    /// The length of the translation part.
    pub fn translation_norm(&self) -> f64 {
        norm(&self.translation)
    }

    /// Whether every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.to_row_major_3x4().iter().all(|v| v.is_finite())
    }
}

/// The angle of a rotation matrix, radians in `[0, π]`, as the KITTI devkit's
/// `rotationError` and kitti-odom-eval's `rotation_error` compute it:
/// `acos(max(min(0.5·(tr R − 1), 1), −1))`.
///
/// Kept exactly so because the inputs are not exact rotations: KITTI's ground-truth
/// rotations are orthonormal only to ~1e-7 (6 significant digits in the files), and the
/// trace then differs from that of the nearest rotation by ~1e-7, which moves a small
/// angle by ~1e-7 / sin θ. evo's `so3_log_angle` (via scipy) projects onto SO(3) first,
/// so on raw KITTI ground truth it gives slightly different RPE angles (up to ~1e-2
/// relative at 2 mrad); on exact rotations all agree. `acos` also has a precision floor:
/// a rounding of 1e-16 in the trace reads as ~1.5e-8 rad, so "zero" rotation errors come
/// out as up to a few 1e-8 rad.
pub fn rotation_angle(r: &Mat3) -> f64 {
    let d = 0.5 * (r[0][0] + r[1][1] + r[2][2] - 1.0);
    d.clamp(-1.0, 1.0).acos()
}

/// A rotation of `angle` radians about a unit `axis` (Rodrigues).
pub fn axis_angle(axis: Vec3, angle: f64) -> Mat3 {
    let n = norm(&axis);
    let [x, y, z] = [axis[0] / n, axis[1] / n, axis[2] / n];
    let (s, c) = angle.sin_cos();
    let k = 1.0 - c;
    [
        [c + x * x * k, x * y * k - z * s, x * z * k + y * s],
        [y * x * k + z * s, c + y * y * k, y * z * k - x * s],
        [z * x * k - y * s, z * y * k + x * s, c + z * z * k],
    ]
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = a[r][0] * b[0][c] + a[r][1] * b[1][c] + a[r][2] * b[2][c];
        }
    }
    m
}

pub fn transpose(a: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = a[c][r];
        }
    }
    m
}

pub fn mat_vec(a: &Mat3, v: &Vec3) -> Vec3 {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

pub fn det(a: &Mat3) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
}

/// The inverse of a 3x3 matrix (adjugate over determinant); `None` when singular.
pub fn inverse3(a: &Mat3) -> Option<Mat3> {
    let d = det(a);
    if d == 0.0 || !d.is_finite() {
        return None;
    }
    let c =
        |r0: usize, c0: usize, r1: usize, c1: usize| a[r0][c0] * a[r1][c1] - a[r0][c1] * a[r1][c0];
    let adj = [
        [c(1, 1, 2, 2), -c(0, 1, 2, 2), c(0, 1, 1, 2)],
        [-c(1, 0, 2, 2), c(0, 0, 2, 2), -c(0, 0, 1, 2)],
        [c(1, 0, 2, 1), -c(0, 0, 2, 1), c(0, 0, 1, 1)],
    ];
    Some(adj.map(|row| row.map(|v| v / d)))
}

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn dot(a: &Vec3, b: &Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: &Vec3, b: &Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub fn norm(a: &Vec3) -> f64 {
    dot(a, a).sqrt()
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    #[test]
    fn inverse_and_compose() {
        let p = Pose::new(axis_angle([1.0, 2.0, 3.0], 0.7), [1.0, -2.0, 0.5]);
        let id = p.compose(&p.inverse());
        for r in 0..3 {
            for c in 0..3 {
                assert!((id.rotation[r][c] - IDENTITY3[r][c]).abs() < 1e-15);
            }
            assert!(id.translation[r].abs() < 1e-15);
        }
        assert_eq!(Pose::from_row_major_3x4(&p.to_row_major_3x4()), p);
        let a = [[2.0, 1.0, 0.5], [-1.0, 3.0, 0.25], [0.0, 1.0, 4.0]];
        let i = mat_mul(&a, &inverse3(&a).unwrap());
        for r in 0..3 {
            for c in 0..3 {
                assert!((i[r][c] - IDENTITY3[r][c]).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn rotation_angle_matches_axis_angle() {
        for &a in &[1e-3, 0.5, 2.0, 3.1] {
            let r = axis_angle([0.3, -1.0, 0.2], a);
            assert!((rotation_angle(&r) - a).abs() < 1e-12, "{a}");
        }
        // acos's floor near zero.
        assert!(rotation_angle(&axis_angle([0.3, -1.0, 0.2], 1e-9)) < 5e-8);
        assert_eq!(rotation_angle(&IDENTITY3), 0.0);
        assert!((det(&axis_angle([0.3, -1.0, 0.2], 1.0)) - 1.0).abs() < 1e-15);
    }
}
