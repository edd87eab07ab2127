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
