//! Centred finite differences on 2D node-centred grids (x fastest), periodic
//! or free.
//!
//! In the remeshed vortex method the grid carries the vorticity only where
//! particles live plus a margin, so on free grids:
//!
//! * first derivatives (of the stream function, which does *not* vanish at
//!   the grid edge) drop to second-order centred differences next to the edge
//!   and to second-order one-sided differences on the edge nodes;
//! * the Laplacian (of the vorticity, used for diffusion, which does vanish
//!   beyond the particles) treats values outside the grid as zero.
//!
//! All operators are parallel over rows and allocate nothing.

use crate::core::interpolation::Boundary;
use rayon::prelude::*;

/// Accuracy of centred first derivatives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FdOrder {
    /// `(f[i+1] - f[i-1]) / 2h`, error `h^2 f'''/6`.
    Second,
    /// `(f[i-2] - 8 f[i-1] + 8 f[i+1] - f[i+2]) / 12h`, error `h^4 f^(5)/30`.
    Fourth,
}

/// Derivative stencil at index `i` of an axis of `n` nodes: node indices,
/// coefficients (to be divided by h) and number of terms.
#[inline]
pub fn first_derivative_stencil(
    i: usize,
    n: usize,
    bc: Boundary,
    order: FdOrder,
) -> ([usize; 4], [f64; 4], usize) {
    let wrap = |k: i64| k.rem_euclid(n as i64) as usize;
    let ii = i as i64;
    match bc {
        Boundary::Periodic => match order {
            FdOrder::Second => ([wrap(ii - 1), wrap(ii + 1), 0, 0], [-0.5, 0.5, 0.0, 0.0], 2),
            FdOrder::Fourth => (
                [wrap(ii - 2), wrap(ii - 1), wrap(ii + 1), wrap(ii + 2)],
                [1.0 / 12.0, -8.0 / 12.0, 8.0 / 12.0, -1.0 / 12.0],
                4,
            ),
        },
        Boundary::Free => {
            assert!(n >= 3, "free-grid differences need >= 3 nodes");
            if order == FdOrder::Fourth && i >= 2 && i + 2 < n {
                (
                    [i - 2, i - 1, i + 1, i + 2],
                    [1.0 / 12.0, -8.0 / 12.0, 8.0 / 12.0, -1.0 / 12.0],
                    4,
                )
            } else if i >= 1 && i + 1 < n {
                ([i - 1, i + 1, 0, 0], [-0.5, 0.5, 0.0, 0.0], 2)
            } else if i == 0 {
                ([0, 1, 2, 0], [-1.5, 2.0, -0.5, 0.0], 3)
            } else {
                ([n - 1, n - 2, n - 3, 0], [1.5, -2.0, 0.5, 0.0], 3)
            }
        }
    }
}

/// Halo width (on each side) beyond which [`ddx_row`] uses the interior
/// formula.
fn halo(order: FdOrder) -> usize {
    match order {
        FdOrder::Second => 1,
        FdOrder::Fourth => 2,
    }
}

/// d/dx along one row: `out[i] = scale * df/dx (i)`.
#[inline]
fn ddx_row(row: &[f64], out: &mut [f64], inv_h: f64, scale: f64, bc: Boundary, order: FdOrder) {
    let n = row.len();
    let g = halo(order);
    let s = scale * inv_h;
    if n > 2 * g {
        match order {
            FdOrder::Second => {
                let c = 0.5 * s;
                for i in 1..n - 1 {
                    out[i] = c * (row[i + 1] - row[i - 1]);
                }
            }
            FdOrder::Fourth => {
                let c1 = s * (8.0 / 12.0);
                let c2 = s * (1.0 / 12.0);
                for i in 2..n - 2 {
                    out[i] = c1 * (row[i + 1] - row[i - 1]) - c2 * (row[i + 2] - row[i - 2]);
                }
            }
        }
    }
    let edge = |i: usize, out: &mut [f64]| {
        let (idx, c, m) = first_derivative_stencil(i, n, bc, order);
        out[i] = s * (0..m).map(|k| c[k] * row[idx[k]]).sum::<f64>();
    };
    if n > 2 * g {
        for i in (0..g).chain(n - g..n) {
            edge(i, out);
        }
    } else {
        for i in 0..n {
            edge(i, out);
        }
    }
}

/// `out = scale * df/dy` for row `j`.
#[inline]
#[allow(clippy::too_many_arguments)]
fn ddy_row(
    f: &[f64],
    nx: usize,
    ny: usize,
    j: usize,
    out: &mut [f64],
    inv_h: f64,
    scale: f64,
    bc: Boundary,
    order: FdOrder,
) {
    let (idx, c, m) = first_derivative_stencil(j, ny, bc, order);
    let s = scale * inv_h;
    let r0 = &f[idx[0] * nx..idx[0] * nx + nx];
    let r1 = &f[idx[1] * nx..idx[1] * nx + nx];
    match m {
        2 => {
            for i in 0..nx {
                out[i] = s * (c[0] * r0[i] + c[1] * r1[i]);
            }
        }
        3 => {
            let r2 = &f[idx[2] * nx..idx[2] * nx + nx];
            for i in 0..nx {
                out[i] = s * (c[0] * r0[i] + c[1] * r1[i] + c[2] * r2[i]);
            }
        }
        _ => {
            let r2 = &f[idx[2] * nx..idx[2] * nx + nx];
            let r3 = &f[idx[3] * nx..idx[3] * nx + nx];
            for i in 0..nx {
                out[i] = s * (c[0] * r0[i] + c[1] * r1[i] + c[2] * r2[i] + c[3] * r3[i]);
            }
        }
    }
}

/// `out = df/dx` (2D field `nx * ny`, spacing `h`).
pub fn ddx(f: &[f64], nx: usize, ny: usize, h: f64, bc: Boundary, order: FdOrder, out: &mut [f64]) {
    assert!(f.len() == nx * ny && out.len() == nx * ny);
    out.par_chunks_mut(nx)
        .zip(f.par_chunks(nx))
        .for_each(|(o, r)| ddx_row(r, o, 1.0 / h, 1.0, bc, order));
}

/// `out = df/dy`.
pub fn ddy(f: &[f64], nx: usize, ny: usize, h: f64, bc: Boundary, order: FdOrder, out: &mut [f64]) {
    assert!(f.len() == nx * ny && out.len() == nx * ny);
    out.par_chunks_mut(nx)
        .enumerate()
        .for_each(|(j, o)| ddy_row(f, nx, ny, j, o, 1.0 / h, 1.0, bc, order));
}

/// Velocity from the stream function, `u = dpsi/dy`, `v = -dpsi/dx`
/// (Koumoutsakos et al., section 2.2.2: `u = curl(psi e_z)`), in one fused
/// parallel pass.
#[allow(clippy::too_many_arguments)]
pub fn curl_of_stream_function(
    psi: &[f64],
    nx: usize,
    ny: usize,
    h: f64,
    bc: Boundary,
    order: FdOrder,
    u: &mut [f64],
    v: &mut [f64],
) {
    assert!(psi.len() == nx * ny && u.len() == nx * ny && v.len() == nx * ny);
    let inv_h = 1.0 / h;
    u.par_chunks_mut(nx)
        .zip(v.par_chunks_mut(nx))
        .enumerate()
        .for_each(|(j, (ur, vr))| {
            ddy_row(psi, nx, ny, j, ur, inv_h, 1.0, bc, order);
            ddx_row(&psi[j * nx..(j + 1) * nx], vr, inv_h, -1.0, bc, order);
        });
}

/// Five-point Laplacian `(f_E + f_W + f_N + f_S - 4 f) / h^2` (second order).
/// Free grids read zero outside (homogeneous Dirichlet one cell beyond the
/// edge), which is exact for vorticity that vanishes there.
pub fn laplacian(f: &[f64], nx: usize, ny: usize, h: f64, bc: Boundary, out: &mut [f64]) {
    assert!(f.len() == nx * ny && out.len() == nx * ny);
    assert!(nx >= 2 && ny >= 2);
    let c = 1.0 / (h * h);
    let periodic = bc == Boundary::Periodic;
    out.par_chunks_mut(nx).enumerate().for_each(|(j, o)| {
        let row = &f[j * nx..(j + 1) * nx];
        let north = if j + 1 < ny {
            Some(&f[(j + 1) * nx..(j + 2) * nx])
        } else if periodic {
            Some(&f[..nx])
        } else {
            None
        };
        let south = if j > 0 {
            Some(&f[(j - 1) * nx..j * nx])
        } else if periodic {
            Some(&f[(ny - 1) * nx..])
        } else {
            None
        };
        for i in 1..nx - 1 {
            o[i] = row[i + 1] + row[i - 1] - 4.0 * row[i];
        }
        let (w0, e_last) = if periodic {
            (row[nx - 1], row[0])
        } else {
            (0.0, 0.0)
        };
        o[0] = row[1] + w0 - 4.0 * row[0];
        o[nx - 1] = e_last + row[nx - 2] - 4.0 * row[nx - 1];
        if let Some(nr) = north {
            for i in 0..nx {
                o[i] += nr[i];
            }
        }
        if let Some(sr) = south {
            for i in 0..nx {
                o[i] += sr[i];
            }
        }
        for v in o.iter_mut() {
            *v *= c;
        }
    });
}

/// One explicit second-order Runge-Kutta (Heun) step of the heat equation
/// `df/dt = nu lap(f)` with the 5-point Laplacian, in place:
/// `b = f + nu dt lap(f)`, `f <- (f + b)/2 + nu dt/2 lap(b)`.
///
/// Stable for `nu dt / h^2 <= 1/4`: the Laplacian's spectrum is
/// `[-8/h^2, 0]` and Heun's stability interval on the negative real axis is
/// `[-2, 0]`. The update is conservative: `sum(f)` changes only by the flux
/// through the edge of a free grid, which is zero when `f` vanishes on the
/// edge nodes (keep a margin of 2 empty cells). `a` and `b` are scratch.
#[allow(clippy::too_many_arguments)]
pub fn diffuse_heun(
    f: &mut [f64],
    nx: usize,
    ny: usize,
    h: f64,
    bc: Boundary,
    nu_dt: f64,
    a: &mut Vec<f64>,
    b: &mut Vec<f64>,
) {
    let n = nx * ny;
    assert_eq!(f.len(), n);
    a.resize(n, 0.0);
    b.resize(n, 0.0);
    laplacian(f, nx, ny, h, bc, a);
    b.par_chunks_mut(8192)
        .zip(f.par_chunks(8192).zip(a.par_chunks(8192)))
        .for_each(|(bb, (ff, aa))| {
            for k in 0..bb.len() {
                bb[k] = ff[k] + nu_dt * aa[k];
            }
        });
    laplacian(b, nx, ny, h, bc, a);
    f.par_chunks_mut(8192)
        .zip(b.par_chunks(8192).zip(a.par_chunks(8192)))
        .for_each(|(ff, (bb, aa))| {
            for k in 0..ff.len() {
                ff[k] = 0.5 * (ff[k] + bb[k]) + 0.5 * nu_dt * aa[k];
            }
        });
}

/// `max over nodes of |grad u|_F = sqrt(u_x^2 + u_y^2 + v_x^2 + v_y^2)`
/// with second-order differences (one-sided on free edges). This is the
/// quantity bounded by the Lagrangian CFL condition `dt |grad u| <= C`
/// (Koumoutsakos et al., section 2.3.2): it measures how fast particle
/// trajectories cross, independently of the grid spacing.
pub fn max_velocity_gradient(
    u: &[f64],
    v: &[f64],
    nx: usize,
    ny: usize,
    h: f64,
    bc: Boundary,
) -> f64 {
    assert!(u.len() == nx * ny && v.len() == nx * ny);
    let inv2h = 0.5 / h;
    (0..ny)
        .into_par_iter()
        .map(|j| {
            let (jy, cy, my) = first_derivative_stencil(j, ny, bc, FdOrder::Second);
            let mut best: f64 = 0.0;
            for i in 0..nx {
                let (ux, vx) = if i >= 1 && i + 1 < nx {
                    let k = j * nx + i;
                    ((u[k + 1] - u[k - 1]) * inv2h, (v[k + 1] - v[k - 1]) * inv2h)
                } else {
                    let (ix, cx, mx) = first_derivative_stencil(i, nx, bc, FdOrder::Second);
                    let mut a = 0.0;
                    let mut b = 0.0;
                    for k in 0..mx {
                        a += cx[k] * u[j * nx + ix[k]];
                        b += cx[k] * v[j * nx + ix[k]];
                    }
                    (2.0 * a * inv2h, 2.0 * b * inv2h)
                };
                let mut uy = 0.0;
                let mut vy = 0.0;
                for k in 0..my {
                    uy += cy[k] * u[jy[k] * nx + i];
                    vy += cy[k] * v[jy[k] * nx + i];
                }
                uy *= 2.0 * inv2h;
                vy *= 2.0 * inv2h;
                best = best.max(ux * ux + uy * uy + vx * vx + vy * vy);
            }
            best
        })
        .reduce(|| 0.0, f64::max)
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(nx: usize, ny: usize, h: f64, x0: f64, f: impl Fn(f64, f64) -> f64) -> Vec<f64> {
        let mut v = vec![0.0; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                v[i + nx * j] = f(x0 + i as f64 * h, x0 + j as f64 * h);
            }
        }
        v
    }

    fn max_err(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    /// Measured orders of d/dx, d/dy (periodic, both orders; free with edge
    /// closures) and of the Laplacian.
    #[test]
    fn convergence_orders_of_derivatives() {
        let tau = std::f64::consts::TAU;
        let f = |x: f64, y: f64| (x + 0.3).sin() * (2.0 * y).cos() + (x - y).cos();
        let fx = |x: f64, y: f64| (x + 0.3).cos() * (2.0 * y).cos() - (x - y).sin();
        let fy = |x: f64, y: f64| -2.0 * (x + 0.3).sin() * (2.0 * y).sin() + (x - y).sin();
        let lap = |x: f64, y: f64| -5.0 * (x + 0.3).sin() * (2.0 * y).cos() - 2.0 * (x - y).cos();
        for (bc, order, expect) in [
            (Boundary::Periodic, FdOrder::Second, 2.0),
            (Boundary::Periodic, FdOrder::Fourth, 4.0),
            (Boundary::Free, FdOrder::Fourth, 2.0), // edges are second order
        ] {
            let mut errs = Vec::new();
            for n in [32usize, 64] {
                let h = tau / n as f64;
                let g = sample(n, n, h, 0.0, f);
                let mut dx = vec![0.0; n * n];
                let mut dy = vec![0.0; n * n];
                ddx(&g, n, n, h, bc, order, &mut dx);
                ddy(&g, n, n, h, bc, order, &mut dy);
                let e = max_err(&dx, &sample(n, n, h, 0.0, fx))
                    .max(max_err(&dy, &sample(n, n, h, 0.0, fy)));
                errs.push(e);
            }
            let p = (errs[0] / errs[1]).log2();
            eprintln!("d/dx,d/dy {bc:?} {order:?}: max errors {errs:?}, order {p:.2}");
            assert!(
                p > expect - 0.2,
                "{bc:?} {order:?}: order {p:.2} errors {errs:?}"
            );
        }
        // Laplacian, periodic.
        let mut errs = Vec::new();
        for n in [32usize, 64] {
            let h = tau / n as f64;
            let g = sample(n, n, h, 0.0, f);
            let mut l = vec![0.0; n * n];
            laplacian(&g, n, n, h, Boundary::Periodic, &mut l);
            errs.push(max_err(&l, &sample(n, n, h, 0.0, lap)));
        }
        let p = (errs[0] / errs[1]).log2();
        eprintln!("periodic laplacian: max errors {errs:?}, order {p:.2}");
        assert!(p > 1.9, "laplacian order {p:.2}, errors {errs:?}");
    }

    #[test]
    fn free_laplacian_of_compact_gaussian_and_sum_rule() {
        // A Gaussian that vanishes before the edge: interior second order and
        // sum(lap) == 0 up to the (tiny) flux through the edge.
        let mut errs = Vec::new();
        for n in [64usize, 128] {
            let h = 8.0 / n as f64;
            let g = sample(n, n, h, -4.0, |x, y| (-2.0 * (x * x + y * y)).exp());
            let mut l = vec![0.0; n * n];
            laplacian(&g, n, n, h, Boundary::Free, &mut l);
            let ex = sample(n, n, h, -4.0, |x, y| {
                let r2 = x * x + y * y;
                (16.0 * r2 - 8.0) * (-2.0 * r2).exp()
            });
            errs.push(max_err(&l, &ex));
            let s: f64 = l.iter().sum::<f64>() * h * h;
            assert!(s.abs() < 1e-10, "sum of laplacian {s}");
        }
        let p = (errs[0] / errs[1]).log2();
        eprintln!("free 5-point laplacian: errors {errs:?}, order {p:.2}");
        assert!(p > 1.9, "order {p:.2} {errs:?}");
    }

    /// Heun diffusion of a Gaussian: second order in h at fixed
    /// `nu dt / h^2`, conservative, and unstable above the stability limit.
    #[test]
    fn heun_diffusion_converges_conserves_and_has_its_stability_limit() {
        let nu = 0.1;
        let t_end = 0.5;
        let heat = |x: f64, y: f64, t: f64| {
            let s = 0.04 + 4.0 * nu * t;
            (-(x * x + y * y) / s).exp() / s
        };
        let mut errs = Vec::new();
        for n in [48usize, 96, 192] {
            let h = 6.0 / n as f64;
            let steps = (t_end / (0.2 * h * h / nu)).ceil() as usize;
            let dt = t_end / steps as f64;
            let mut f = sample(n, n, h, -3.0, |x, y| heat(x, y, 0.0));
            let m0: f64 = f.iter().sum();
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for _ in 0..steps {
                diffuse_heun(&mut f, n, n, h, Boundary::Free, nu * dt, &mut a, &mut b);
            }
            let m1: f64 = f.iter().sum();
            assert!((m1 - m0).abs() < 1e-12 * m0, "mass {m0} -> {m1}");
            let ex = sample(n, n, h, -3.0, |x, y| heat(x, y, t_end));
            let num: f64 = f.iter().zip(&ex).map(|(p, q)| (p - q).powi(2)).sum();
            let den: f64 = ex.iter().map(|q| q * q).sum();
            errs.push((num / den).sqrt());
        }
        let p1 = (errs[0] / errs[1]).log2();
        let p2 = (errs[1] / errs[2]).log2();
        eprintln!("Heun diffusion: rel L2 {errs:?}, orders {p1:.2} {p2:.2}");
        assert!(
            p1 > 1.8 && p2 > 1.8,
            "orders {p1:.2} {p2:.2}, errors {errs:?}"
        );
        // Checkerboard (the stiffest mode) decays at nu dt/h^2 = 0.25, grows at 0.3.
        for (r, grows) in [(0.25, false), (0.3, true)] {
            let n = 16;
            let mut f: Vec<f64> = (0..n * n)
                .map(|k| if (k % n + k / n) % 2 == 0 { 1.0 } else { -1.0 })
                .collect();
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for _ in 0..50 {
                diffuse_heun(&mut f, n, n, 1.0, Boundary::Periodic, r, &mut a, &mut b);
            }
            let m = f.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert_eq!(m > 1.0, grows, "nu dt/h^2 = {r}: amplitude {m}");
        }
    }

    #[test]
    fn curl_and_velocity_gradient_of_solid_body_rotation() {
        // psi = -(x^2 + y^2)/2 * Om -> u = -Om y, v = Om x, |grad u|_F = sqrt(2) Om.
        let om = 0.7;
        let n = 20;
        let h = 0.1;
        let psi = sample(n, n, h, -1.0, |x, y| -0.5 * om * (x * x + y * y));
        let mut u = vec![0.0; n * n];
        let mut v = vec![0.0; n * n];
        curl_of_stream_function(
            &psi,
            n,
            n,
            h,
            Boundary::Free,
            FdOrder::Fourth,
            &mut u,
            &mut v,
        );
        let ue = sample(n, n, h, -1.0, |_, y| -om * y);
        let ve = sample(n, n, h, -1.0, |x, _| om * x);
        assert!(max_err(&u, &ue) < 1e-12 && max_err(&v, &ve) < 1e-12);
        let g = max_velocity_gradient(&u, &v, n, n, h, Boundary::Free);
        assert!((g - std::f64::consts::SQRT_2 * om).abs() < 1e-12, "{g}");
    }
}
