//! Trajectory alignment: Umeyama's least-squares similarity (with or without scale) on
//! positions, and kitti-odom-eval's uncentred scale fit.

use serde::{Deserialize, Serialize};

use super::pose::{
    cross, det, dot, mat_mul, mat_vec, norm, scale, sub, transpose, Mat3, Vec3, IDENTITY3,
};
use super::OdometryError;

/// How the prediction is aligned to the ground truth before the errors are computed, as
/// kitti-odom-eval's `--align` does it (after both trajectories are re-based to their first
/// frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Alignment {
    /// No alignment.
    #[serde(rename = "none")]
    None,
    /// Translations multiplied by `Σ p·g / Σ p·p` over positions (no centring).
    #[serde(rename = "scale")]
    Scale,
    /// Umeyama without scale: rotation and translation (`with_scale = False`).
    #[serde(rename = "6dof")]
    SixDof,
    /// Umeyama with scale: rotation, translation and scale. The default.
    #[default]
    #[serde(rename = "7dof")]
    SevenDof,
}

impl Alignment {
    /// The name kitti-odom-eval's `--align` takes (`none` for no alignment).
    pub fn as_str(&self) -> &'static str {
        match self {
            Alignment::None => "none",
            Alignment::Scale => "scale",
            Alignment::SixDof => "6dof",
            Alignment::SevenDof => "7dof",
        }
    }
}

impl std::fmt::Display for Alignment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Alignment {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "none" => Ok(Alignment::None),
            "scale" => Ok(Alignment::Scale),
            "6dof" => Ok(Alignment::SixDof),
            "7dof" => Ok(Alignment::SevenDof),
            other => Err(format!(
                "unknown alignment {other:?}: expected none, scale, 6dof or 7dof"
            )),
        }
    }
}

/// `x ↦ scale · R x + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Similarity {
    pub rotation: Mat3,
    pub translation: Vec3,
    pub scale: f64,
}

impl Similarity {
    pub const IDENTITY: Similarity = Similarity {
        rotation: IDENTITY3,
        translation: [0.0; 3],
        scale: 1.0,
    };

    /// Applies the transform to a point.
    pub fn apply(&self, x: &Vec3) -> Vec3 {
        let r = mat_vec(&self.rotation, x);
        [
            self.scale * r[0] + self.translation[0],
            self.scale * r[1] + self.translation[1],
            self.scale * r[2] + self.translation[2],
        ]
    }
}

/// Umeyama (1991): the `(R, t, c)` minimising `Σ |dst_i − (c R src_i + t)|²`, as evo's and
/// kitti-odom-eval's `umeyama_alignment(src, dst, with_scale)` compute it: covariance
/// `Σ = 1/n Σ (dst_i − μ_dst)(src_i − μ_src)ᵀ = U D Vᵀ`, `S = diag(1, 1, ±1)` (−1 when
/// `det U · det V < 0`), `R = U S Vᵀ`, `c = tr(D S) / σ²_src` (1 without scale),
/// `t = μ_dst − c R μ_src`.
///
/// With fewer than three non-collinear points the rotation is not unique (any rotation
/// about the line fits); this returns one of them.
pub fn umeyama(src: &[Vec3], dst: &[Vec3], with_scale: bool) -> Result<Similarity, OdometryError> {
    if src.len() != dst.len() {
        return Err(OdometryError::LengthMismatch {
            gt: dst.len(),
            pred: src.len(),
        });
    }
    let n = src.len();
    if n == 0 {
        return Err(OdometryError::TooFewFrames {
            frames: 0,
            needed: 1,
        });
    }
    let inv_n = 1.0 / n as f64;
    let mean = |pts: &[Vec3]| {
        let mut m = [0.0; 3];
        for p in pts {
            for k in 0..3 {
                m[k] += p[k];
            }
        }
        scale(m, inv_n)
    };
    let (mu_src, mu_dst) = (mean(src), mean(dst));
    let mut var_src = 0.0;
    let mut cov = [[0.0; 3]; 3];
    for (s, d) in src.iter().zip(dst) {
        let (ds, dd) = (sub(*s, mu_src), sub(*d, mu_dst));
        var_src += dot(&ds, &ds);
        for r in 0..3 {
            for c in 0..3 {
                cov[r][c] += dd[r] * ds[c];
            }
        }
    }
    var_src *= inv_n;
    for row in cov.iter_mut() {
        for v in row.iter_mut() {
            *v *= inv_n;
        }
    }
    let (u, d, v) = svd3(&cov);
    let mut s = [1.0, 1.0, 1.0];
    if det(&u) * det(&v) < 0.0 {
        s[2] = -1.0;
    }
    let us = [
        [u[0][0] * s[0], u[0][1] * s[1], u[0][2] * s[2]],
        [u[1][0] * s[0], u[1][1] * s[1], u[1][2] * s[2]],
        [u[2][0] * s[0], u[2][1] * s[1], u[2][2] * s[2]],
    ];
    let rotation = mat_mul(&us, &transpose(&v));
    let c = if with_scale {
        if var_src.is_nan() || var_src <= 0.0 {
            return Err(OdometryError::Degenerate(
                "the predicted positions all coincide: no scale can be fitted".into(),
            ));
        }
        (d[0] * s[0] + d[1] * s[1] + d[2] * s[2]) / var_src
    } else {
        1.0
    };
    let t = sub(mu_dst, scale(mat_vec(&rotation, &mu_src), c));
    Ok(Similarity {
        rotation,
        translation: t,
        scale: c,
    })
}

/// kitti-odom-eval's `scale_lse_solver(pred, gt)`: `Σ p·g / Σ p·p` over the positions,
/// uncentred.
pub fn scale_lse(src: &[Vec3], dst: &[Vec3]) -> Result<f64, OdometryError> {
    let (mut num, mut den) = (0.0, 0.0);
    for (p, g) in src.iter().zip(dst) {
        num += dot(p, g);
        den += dot(p, p);
    }
    if den.is_nan() || den <= 0.0 {
        return Err(OdometryError::Degenerate(
            "the predicted positions are all at the origin: no scale can be fitted".into(),
        ));
    }
    Ok(num / den)
}

/// Singular value decomposition of a 3x3 matrix by one-sided (Hestenes) Jacobi rotations:
/// `a = U diag(σ) Vᵀ` with `σ` sorted descending, `U` and `V` orthogonal (`U` is completed
/// by cross products where `a` is rank-deficient).
pub fn svd3(a: &Mat3) -> (Mat3, [f64; 3], Mat3) {
    const PAIRS: [(usize, usize); 3] = [(0, 1), (0, 2), (1, 2)];
    let mut w = *a;
    let mut v = IDENTITY3;
    for _sweep in 0..100 {
        let mut rotated = false;
        for &(p, q) in &PAIRS {
            let (mut alpha, mut beta, mut gamma) = (0.0, 0.0, 0.0);
            for row in &w {
                alpha += row[p] * row[p];
                beta += row[q] * row[q];
                gamma += row[p] * row[q];
            }
            if gamma == 0.0 || gamma.abs() <= f64::EPSILON * (alpha * beta).sqrt() {
                continue;
            }
            rotated = true;
            let zeta = (beta - alpha) / (2.0 * gamma);
            let t = if zeta.abs() > 1e150 {
                0.5 / zeta
            } else {
                zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt())
            };
            let c = 1.0 / (1.0 + t * t).sqrt();
            let s = c * t;
            for m in [&mut w, &mut v] {
                for row in m.iter_mut() {
                    let (x, y) = (row[p], row[q]);
                    row[p] = c * x - s * y;
                    row[q] = s * x + c * y;
                }
            }
        }
        if !rotated {
            break;
        }
    }
    let col = |m: &Mat3, k: usize| [m[0][k], m[1][k], m[2][k]];
    let mut order = [0usize, 1, 2];
    let sig: [f64; 3] = std::array::from_fn(|k| norm(&col(&w, k)));
    order.sort_by(|&i, &j| sig[j].total_cmp(&sig[i]));
    let sigma = [sig[order[0]], sig[order[1]], sig[order[2]]];
    let mut vs = [[0.0; 3]; 3];
    let mut ucols = [[0.0; 3]; 3];
    for (k, &o) in order.iter().enumerate() {
        for r in 0..3 {
            vs[r][k] = v[r][o];
        }
        ucols[k] = col(&w, o);
    }
    let tol = sigma[0] * 1e-13;
    let rank = if sigma[0] == 0.0 {
        0
    } else {
        sigma.iter().filter(|&&s| s > tol).count()
    };
    for (k, u) in ucols.iter_mut().enumerate().take(rank) {
        *u = scale(*u, 1.0 / sigma[k]);
    }
    if rank == 0 {
        ucols = IDENTITY3;
    }
    if rank == 1 {
        let u0 = ucols[0];
        let axis = (0..3)
            .min_by(|&i, &j| u0[i].abs().total_cmp(&u0[j].abs()))
            .unwrap_or(0);
        let mut e = [0.0; 3];
        e[axis] = 1.0;
        let u1 = cross(&u0, &e);
        ucols[1] = scale(u1, 1.0 / norm(&u1));
    }
    if rank <= 2 {
        ucols[2] = cross(&ucols[0], &ucols[1]);
    }
    let mut u = [[0.0; 3]; 3];
    for (k, uc) in ucols.iter().enumerate() {
        for r in 0..3 {
            u[r][k] = uc[r];
        }
    }
    (u, sigma, vs)
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    fn reconstruct(u: &Mat3, s: &[f64; 3], v: &Mat3) -> Mat3 {
        let us = std::array::from_fn(|r| std::array::from_fn(|c| u[r][c] * s[c]));
        mat_mul(&us, &transpose(v))
    }

    fn assert_orthogonal(m: &Mat3) {
        let p = mat_mul(&transpose(m), m);
        for r in 0..3 {
            for c in 0..3 {
                let want = if r == c { 1.0 } else { 0.0 };
                assert!((p[r][c] - want).abs() < 1e-13, "{m:?}");
            }
        }
    }

    #[test]
    fn svd_full_rank_and_deficient() {
        let cases: [Mat3; 5] = [
            [[2.0, -1.0, 0.3], [0.5, 4.0, -2.0], [1.0, 1.0, 1.0]],
            [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.5, -1.0, 0.0]], // rank 2
            [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [-1.0, -2.0, -3.0]], // rank 1
            [[0.0; 3]; 3],
            [[3.0, 0.0, 0.0], [0.0, -3.0, 0.0], [0.0, 0.0, 1e-300]],
        ];
        for a in &cases {
            let (u, s, v) = svd3(a);
            assert_orthogonal(&u);
            assert_orthogonal(&v);
            assert!(s[0] >= s[1] && s[1] >= s[2] && s[2] >= 0.0);
            let b = reconstruct(&u, &s, &v);
            for r in 0..3 {
                for c in 0..3 {
                    assert!((a[r][c] - b[r][c]).abs() < 1e-13, "{a:?} vs {b:?}");
                }
            }
        }
    }
}
