//! Small f64 linear algebra for the renderer: 3-vectors, 3x3 matrices and rigid poses.
//!
//! Conventions: matrices are row-major `[[f64; 3]; 3]`; a [`Pose`] `T_a_b` maps points in
//! frame `b` to frame `a` (`p_a = R p_b + t`), so a camera pose `T_w_c` has the camera
//! centre at `t` and the camera axes (x right, y down, z forward) as the columns of `R`.

use std::ops::{Add, Mul, Neg, Sub};

#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Vec3(pub f64, pub f64, pub f64);

impl Vec3 {
    pub fn dot(self, o: Vec3) -> f64 {
        self.0 * o.0 + self.1 * o.1 + self.2 * o.2
    }
    pub fn cross(self, o: Vec3) -> Vec3 {
        Vec3(
            self.1 * o.2 - self.2 * o.1,
            self.2 * o.0 - self.0 * o.2,
            self.0 * o.1 - self.1 * o.0,
        )
    }
    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    /// The unit vector; the zero vector stays zero.
    pub fn normalized(self) -> Vec3 {
        let n = self.norm();
        if n > 0.0 {
            self * (1.0 / n)
        } else {
            self
        }
    }
    pub fn get(self, i: usize) -> f64 {
        match i {
            0 => self.0,
            1 => self.1,
            _ => self.2,
        }
    }
}

impl Add for Vec3 {
    type Output = Vec3;
    fn add(self, o: Vec3) -> Vec3 {
        Vec3(self.0 + o.0, self.1 + o.1, self.2 + o.2)
    }
}
impl Sub for Vec3 {
    type Output = Vec3;
    fn sub(self, o: Vec3) -> Vec3 {
        Vec3(self.0 - o.0, self.1 - o.1, self.2 - o.2)
    }
}
impl Neg for Vec3 {
    type Output = Vec3;
    fn neg(self) -> Vec3 {
        Vec3(-self.0, -self.1, -self.2)
    }
}
impl Mul<f64> for Vec3 {
    type Output = Vec3;
    fn mul(self, s: f64) -> Vec3 {
        Vec3(self.0 * s, self.1 * s, self.2 * s)
    }
}

/// Row-major 3x3 matrix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mat3(pub [[f64; 3]; 3]);

impl Mat3 {
    pub const IDENTITY: Mat3 = Mat3([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);

    pub fn from_cols(a: Vec3, b: Vec3, c: Vec3) -> Mat3 {
        Mat3([[a.0, b.0, c.0], [a.1, b.1, c.1], [a.2, b.2, c.2]])
    }
    pub fn col(&self, j: usize) -> Vec3 {
        Vec3(self.0[0][j], self.0[1][j], self.0[2][j])
    }
    pub fn transpose(&self) -> Mat3 {
        let m = &self.0;
        Mat3([
            [m[0][0], m[1][0], m[2][0]],
            [m[0][1], m[1][1], m[2][1]],
            [m[0][2], m[1][2], m[2][2]],
        ])
    }
    pub fn mul_vec(&self, v: Vec3) -> Vec3 {
        let m = &self.0;
        Vec3(
            m[0][0] * v.0 + m[0][1] * v.1 + m[0][2] * v.2,
            m[1][0] * v.0 + m[1][1] * v.1 + m[1][2] * v.2,
            m[2][0] * v.0 + m[2][1] * v.1 + m[2][2] * v.2,
        )
    }
    pub fn mul_mat(&self, o: &Mat3) -> Mat3 {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = (0..3).map(|k| self.0[i][k] * o.0[k][j]).sum();
            }
        }
        Mat3(r)
    }
    /// General inverse (poses read back from 6-digit text are only nearly orthonormal).
    pub fn inverse(&self) -> Option<Mat3> {
        let m = &self.0;
        let c00 = m[1][1] * m[2][2] - m[1][2] * m[2][1];
        let c01 = m[1][2] * m[2][0] - m[1][0] * m[2][2];
        let c02 = m[1][0] * m[2][1] - m[1][1] * m[2][0];
        let det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02;
        if det.abs() < 1e-12 {
            return None;
        }
        let inv = 1.0 / det;
        Some(Mat3([
            [
                c00 * inv,
                (m[0][2] * m[2][1] - m[0][1] * m[2][2]) * inv,
                (m[0][1] * m[1][2] - m[0][2] * m[1][1]) * inv,
            ],
            [
                c01 * inv,
                (m[0][0] * m[2][2] - m[0][2] * m[2][0]) * inv,
                (m[0][2] * m[1][0] - m[0][0] * m[1][2]) * inv,
            ],
            [
                c02 * inv,
                (m[0][1] * m[2][0] - m[0][0] * m[2][1]) * inv,
                (m[0][0] * m[1][1] - m[0][1] * m[1][0]) * inv,
            ],
        ]))
    }
    /// Rotation about the camera y axis (yaw, positive turns +z towards +x), then x (pitch),
    /// then z (roll): `R = Ry(yaw) Rx(pitch) Rz(roll)`.
    pub fn from_yaw_pitch_roll(yaw: f64, pitch: f64, roll: f64) -> Mat3 {
        let (sy, cy) = yaw.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        let (sr, cr) = roll.sin_cos();
        let ry = Mat3([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]]);
        let rx = Mat3([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]]);
        let rz = Mat3([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]]);
        ry.mul_mat(&rx).mul_mat(&rz)
    }
}

/// Rigid transform `T_a_b`: `p_a = r * p_b + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub r: Mat3,
    pub t: Vec3,
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        r: Mat3::IDENTITY,
        t: Vec3(0.0, 0.0, 0.0),
    };

    pub fn translation(t: Vec3) -> Pose {
        Pose {
            r: Mat3::IDENTITY,
            t,
        }
    }
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.r.mul_vec(p) + self.t
    }
    pub fn rotate(&self, d: Vec3) -> Vec3 {
        self.r.mul_vec(d)
    }
    /// `self * o`: first `o`, then `self`.
    pub fn compose(&self, o: &Pose) -> Pose {
        Pose {
            r: self.r.mul_mat(&o.r),
            t: self.r.mul_vec(o.t) + self.t,
        }
    }
    /// Inverse using the general matrix inverse of `r` (exact for nearly-orthonormal `r`).
    pub fn inverse(&self) -> Pose {
        let ri = self.r.inverse().unwrap_or_else(|| self.r.transpose());
        Pose {
            r: ri,
            t: -ri.mul_vec(self.t),
        }
    }
    /// The 12 numbers of a KITTI pose line: `[R | t]` row-major.
    pub fn to_row_major_3x4(&self) -> [f64; 12] {
        let m = &self.r.0;
        [
            m[0][0], m[0][1], m[0][2], self.t.0, m[1][0], m[1][1], m[1][2], self.t.1, m[2][0],
            m[2][1], m[2][2], self.t.2,
        ]
    }
    pub fn from_row_major_3x4(v: &[f64; 12]) -> Pose {
        Pose {
            r: Mat3([[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]]),
            t: Vec3(v[3], v[7], v[11]),
        }
    }
}

/// C's `printf("%.*e")`: `9.295000e+01`, the number format of every KITTI text file.
pub fn fmt_e(x: f64, precision: usize) -> String {
    let x = if x == 0.0 { 0.0 } else { x }; // no "-0.000000e+00"
    let s = format!("{:.*e}", precision, x);
    let (mant, exp) = s.split_once('e').expect("`{:e}` always has an exponent");
    let exp: i32 = exp.parse().expect("`{:e}` exponent is an integer");
    format!(
        "{}e{}{:02}",
        mant,
        if exp < 0 { '-' } else { '+' },
        exp.abs()
    )
}

/// The value a reader gets back after [`fmt_e`]: the renderer uses these rounded values so
/// that the files and the pixels agree exactly.
pub fn round_e(x: f64, precision: usize) -> f64 {
    fmt_e(x, precision)
        .parse()
        .expect("fmt_e output parses as f64")
}

pub fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

pub fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fmt_e_matches_c() {
        assert_eq!(fmt_e(721.5377, 6), "7.215377e+02");
        assert_eq!(fmt_e(0.0, 6), "0.000000e+00");
        assert_eq!(fmt_e(-0.0, 6), "0.000000e+00");
        assert_eq!(fmt_e(-0.004069766, 6), "-4.069766e-03");
        assert_eq!(fmt_e(1.0, 12), "1.000000000000e+00");
    }

    #[test]
    fn pose_inverse_roundtrip() {
        let p = Pose {
            r: Mat3::from_yaw_pitch_roll(0.3, -0.1, 0.05),
            t: Vec3(1.0, -2.0, 3.0),
        };
        let q = p.compose(&p.inverse());
        let x = q.apply(Vec3(0.5, 0.7, -0.2));
        assert!((x - Vec3(0.5, 0.7, -0.2)).norm() < 1e-12);
    }
}
