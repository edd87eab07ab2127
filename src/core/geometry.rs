//! Interface geometry of a level-set function on a node-centred grid:
//! normals `n = grad phi / |grad phi|` and curvature `kappa = div n` (the sum
//! of the principal curvatures in 3D), by centred second-order differences,
//!
//! ```text
//! 2D: kappa = (phi_xx phi_y^2 - 2 phi_x phi_y phi_xy + phi_yy phi_x^2) / |grad phi|^3
//! 3D: kappa = (phi_xx (phi_y^2 + phi_z^2) + phi_yy (phi_x^2 + phi_z^2)
//!             + phi_zz (phi_x^2 + phi_y^2) - 2 phi_x phi_y phi_xy
//!             - 2 phi_x phi_z phi_xz - 2 phi_y phi_z phi_yz) / |grad phi|^3
//! ```
//!
//! so that a circle of radius `r` has `kappa = 1/r` and a sphere `2/r`.
//! Border nodes (no centred stencil) get `n = 0`, `kappa = 0`. Grids have
//! shape `[nx, ny, nz]` (`nz = 1` in 2D), x-fastest.
use crate::core::parallel::for_each_block;

/// Nodes per parallel work unit.
const BLOCK: usize = 4096;

/// Writes the unit normal (`nz = 0` in 2D) and curvature of `phi` at every
/// node. All outputs have the grid's length. Cost: 9 (2D) or 19 (3D)
/// neighbour reads and one square root per node; parallel over node blocks,
/// allocates nothing.
pub fn normals_and_curvature(n: [usize; 3], h: f64, phi: &[f64], outs: [&mut [f64]; 4]) {
    let len = n[0] * n[1] * n[2];
    assert_eq!(phi.len(), len, "phi has the wrong size for the grid");
    let three = n[2] > 1;
    let (sx, sy, sz) = (1usize, n[0], n[0] * n[1]);
    let (ih2, i2h, i4h2) = (1.0 / (h * h), 0.5 / h, 0.25 / (h * h));
    for_each_block(outs, BLOCK, &|start, [ox, oy, oz, ok]: [&mut [f64]; 4]| {
        for k in 0..ox.len() {
            let i = start + k;
            let (ci, cj, ck) = (i % n[0], (i / n[0]) % n[1], i / sz);
            let border = ci == 0
                || ci + 1 == n[0]
                || cj == 0
                || cj + 1 == n[1]
                || (three && (ck == 0 || ck + 1 == n[2]));
            if border {
                (ox[k], oy[k], oz[k], ok[k]) = (0.0, 0.0, 0.0, 0.0);
                continue;
            }
            let p = phi[i];
            let px = (phi[i + sx] - phi[i - sx]) * i2h;
            let py = (phi[i + sy] - phi[i - sy]) * i2h;
            let pxx = (phi[i + sx] - 2.0 * p + phi[i - sx]) * ih2;
            let pyy = (phi[i + sy] - 2.0 * p + phi[i - sy]) * ih2;
            let pxy =
                (phi[i + sx + sy] - phi[i + sx - sy] - phi[i - sx + sy] + phi[i - sx - sy]) * i4h2;
            let (pz, num) = if three {
                let pz = (phi[i + sz] - phi[i - sz]) * i2h;
                let pzz = (phi[i + sz] - 2.0 * p + phi[i - sz]) * ih2;
                let pxz = (phi[i + sx + sz] - phi[i + sx - sz] - phi[i - sx + sz]
                    + phi[i - sx - sz])
                    * i4h2;
                let pyz = (phi[i + sy + sz] - phi[i + sy - sz] - phi[i - sy + sz]
                    + phi[i - sy - sz])
                    * i4h2;
                let num = pxx * (py * py + pz * pz)
                    + pyy * (px * px + pz * pz)
                    + pzz * (px * px + py * py)
                    - 2.0 * (px * py * pxy + px * pz * pxz + py * pz * pyz);
                (pz, num)
            } else {
                (0.0, pxx * py * py - 2.0 * px * py * pxy + pyy * px * px)
            };
            let g = (px * px + py * py + pz * pz).sqrt();
            if g < 1e-12 {
                (ox[k], oy[k], oz[k], ok[k]) = (0.0, 0.0, 0.0, 0.0);
            } else {
                (ox[k], oy[k], oz[k], ok[k]) = (px / g, py / g, pz / g, num / (g * g * g));
            }
        }
    });
}

/// Perimeter of the ellipse of semi-axes `a`, `b` by the Gauss-Kummer
/// series in `((a - b)/(a + b))^2` (60 terms: exact to round-off for axis
/// ratios up to 10).
pub fn ellipse_perimeter(a: f64, b: f64) -> f64 {
    let q = ((a - b) / (a + b)).powi(2);
    let (mut term, mut sum) = (1.0, 1.0);
    for k in 1..60 {
        let c = (0.5 - (k as f64 - 1.0)) / k as f64; // binom(1/2, k) ratio
        term *= c * c * q;
        sum += term;
    }
    std::f64::consts::PI * (a + b) * sum
}

/// Signed distance to the ellipse `x^2/a^2 + y^2/b^2 = 1` (negative
/// inside), by Newton's method on the closest-point parameter (Eberly): a
/// 65-point scan of the quarter ellipse, then Newton to 1e-15.
pub fn ellipse_distance(a: f64, b: f64, x: f64, y: f64) -> f64 {
    use std::f64::consts::PI;
    let (px, py) = (x.abs(), y.abs());
    // Closest point (a cos t, b sin t), t in [0, pi/2]: coarse scan,
    // then Newton on f(t) = (p - e(t)) . e'(t).
    let dist2 = |t: f64| (px - a * t.cos()).powi(2) + (py - b * t.sin()).powi(2);
    let mut t = (0..=64)
        .map(|k| k as f64 * PI / 128.0)
        .min_by(|&u, &v| dist2(u).total_cmp(&dist2(v)))
        .expect("non-empty scan");
    for _ in 0..40 {
        let (s, c) = t.sin_cos();
        let (ex, ey) = (a * c, b * s);
        let f = (px - ex) * (-a * s) + (py - ey) * (b * c);
        let df = -(a * s) * (a * s) - (b * c) * (b * c) - (px - ex) * a * c - (py - ey) * b * s;
        let dt = f / df;
        t = (t - dt).clamp(0.0, PI / 2.0);
        if dt.abs() < 1e-15 {
            break;
        }
    }
    let (s, c) = t.sin_cos();
    let d = (px - a * c).hypot(py - b * s);
    if (px / a).powi(2) + (py / b).powi(2) < 1.0 {
        -d
    } else {
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Largest curvature error over the nodes within `1.5 h` of a circle
    /// (2D) or sphere (3D) of radius `r`, against the exact curvature of
    /// the level set through each node, `(d - 1) / (r + phi)`.
    fn curvature_error(three: bool, m: usize, r: f64) -> f64 {
        let h = 1.0 / (m - 1) as f64;
        let n = [m, m, if three { m } else { 1 }];
        let len = n[0] * n[1] * n[2];
        let c = [0.503, 0.489, 0.511];
        let pos = |i: usize| {
            [
                (i % m) as f64 * h - c[0],
                ((i / m) % m) as f64 * h - c[1],
                if three {
                    (i / (m * m)) as f64 * h - c[2]
                } else {
                    0.0
                },
            ]
        };
        let phi: Vec<f64> = (0..len)
            .map(|i| {
                let p = pos(i);
                (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - r
            })
            .collect();
        let mut out = vec![vec![0.0; len]; 4];
        let [a, b, cc, d] = &mut out[..] else {
            unreachable!()
        };
        normals_and_curvature(n, h, &phi, [a, b, cc, d]);
        let dm1 = if three { 2.0 } else { 1.0 };
        let mut worst: f64 = 0.0;
        for i in 0..len {
            if phi[i].abs() < 1.5 * h && out[3][i] != 0.0 {
                let exact = dm1 / (r + phi[i]);
                worst = worst.max((out[3][i] - exact).abs() / exact);
                let p = pos(i);
                let rr = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let nerr = (out[0][i] - p[0] / rr).abs() + (out[1][i] - p[1] / rr).abs();
                assert!(nerr < 10.0 * h * h / r, "normal error {nerr}");
            }
        }
        worst
    }

    #[test]
    fn circle_and_sphere_curvature_converge_at_second_order() {
        let e2: Vec<f64> = [33, 65, 129]
            .iter()
            .map(|&m| curvature_error(false, m, 0.3))
            .collect();
        let e3: Vec<f64> = [17, 33, 65]
            .iter()
            .map(|&m| curvature_error(true, m, 0.3))
            .collect();
        let o2 = (e2[1] / e2[2]).log2();
        let o3 = (e3[1] / e3[2]).log2();
        eprintln!("curvature: circle {e2:?} order {o2:.2}; sphere {e3:?} order {o3:.2}");
        assert!(
            o2 > 1.8 && o3 > 1.8,
            "circle relative curvature errors {e2:?} (order {o2:.2}), sphere {e3:?} (order {o3:.2})"
        );
    }
}
