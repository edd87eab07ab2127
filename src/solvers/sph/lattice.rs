//! What a kernel does on the initial lattice of a liquid: the square
//! (2D) or cubic (3D) lattice of spacing `dx` that the presets fill with
//! particles. Its kernel sum sets `dfsph`'s particle mass, its gradient
//! moment the pressure the particles feel, its neighbour count the
//! divergence solve's threshold, and its shear stiffness whether a fluid
//! at rest keeps it ([`lattice_shear_stiffness`]).
//!
//! Each function is one pass over the support's lattice nodes (or that
//! times a grid of wave vectors), once per scene.
use crate::core::sph_kernels::FixedKernel;

/// The `D` digits of `m` in base `base`, lowest first: the index of the
/// `m`-th point of a grid of `base^D` points.
pub(crate) fn digits<const D: usize>(mut m: usize, base: usize) -> [usize; D] {
    std::array::from_fn(|_| {
        let k = m % base;
        m /= base;
        k
    })
}

/// Calls `f` with the offset of every node of the lattice of spacing `dx`
/// strictly inside the support of `kernel` around the origin, the origin
/// excluded.
pub(crate) fn for_lattice_neighbours<const D: usize>(
    kernel: &FixedKernel,
    dx: f64,
    mut f: impl FnMut([f64; D]),
) {
    let n = (kernel.radius() / dx).ceil() as usize;
    let span = 2 * n + 1;
    let r2max = kernel.radius() * kernel.radius();
    for m in 0..span.pow(D as u32) {
        let x = digits::<D>(m, span).map(|k| (k as f64 - n as f64) * dx);
        let r2: f64 = x.iter().map(|v| v * v).sum();
        if r2 > 0.0 && r2 < r2max {
            f(x);
        }
    }
}

/// `W(0) + sum W(|x|)` over the lattice nodes of spacing `dx` around the
/// origin: the summation density of a full lattice, over `m`.
pub fn lattice_kernel_sum<const D: usize>(kernel: &FixedKernel, dx: f64) -> f64 {
    let mut s = kernel.w0();
    for_lattice_neighbours::<D>(kernel, dx, |x| {
        s += kernel.w(x.iter().map(|v| v * v).sum::<f64>().sqrt());
    });
    s
}

/// `-sum_j x_ja^2 F(x_j)` over the lattice nodes (`grad W = F x`): the
/// first moment of the kernel gradient per unit particle volume. Times a
/// particle volume `V` it is the factor by which the lattice's SPH
/// gradient of a linear field, `sum_j V (p_j - p_i) grad W_ij` or the
/// symmetric `sum_j V (p_i + p_j) grad W_ij`, misses the exact one (1 in
/// the continuum): with `V = dx^D` (`wcsph`'s volume) 0.974 for Wendland
/// C2 at h/dx = 1.3 in 2D, 0.9905 at 1.4, 0.997 at 1.5.
pub fn lattice_gradient_sum<const D: usize>(kernel: &FixedKernel, dx: f64) -> f64 {
    let mut s = 0.0;
    for_lattice_neighbours::<D>(kernel, dx, |x| {
        let r = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        let (_, f) = kernel.w_and_grad(r);
        s -= f * x[0] * x[0];
    });
    s
}

/// First moment of the symmetric pressure gradient on the full lattice of
/// spacing `dx` at rest density (particle volume `V = 1 /`
/// [`lattice_kernel_sum`]): a pressure rising linearly along an axis,
/// `p = x_a`, has the SPH gradient `sum_j V (p_i + p_j) grad W_ij = c e_a`
/// with `c = -V sum_j x_ja^2 W'(r_j) / r_j`, which the continuum makes 1.
/// The pressure whose exact gradient the particles feel is `c` times the
/// solves' `rho k`: 0.9923 for Wendland C2 at h/dx = 1.5 in 2D (the sum of
/// `grad W` is 0.26 % short, the particle volume 0.51 %), 0.9980 at 2.0.
/// Cost: one pass over the support's lattice nodes, once per scene.
pub fn lattice_gradient_moment<const D: usize>(kernel: &FixedKernel, dx: f64) -> f64 {
    lattice_gradient_sum::<D>(kernel, dx) / lattice_kernel_sum::<D>(kernel, dx)
}

/// Number of lattice nodes (the centre included) strictly inside the
/// kernel support.
pub fn lattice_neighbours<const D: usize>(kernel: &FixedKernel, dx: f64) -> usize {
    let mut n = 1;
    for_lattice_neighbours::<D>(kernel, dx, |_| n += 1);
    n
}

/// Smallest shear stiffness of the lattice of spacing `dx` under a
/// uniform positive pressure, relative to `sum_j |F(x_j)|`: negative when
/// some displacement wave that keeps the density grows (the lattice is
/// unstable at rest under pressure), positive when none does.
///
/// Linearised about the lattice, the pressure force `-sum_j m (2 p /
/// rho^2) grad W_ij` moves a displacement wave `u_j = u exp(i q . x_j)` by
/// `-(2 p m / rho^2) M(q) u`, with `M(q) = sum_j Hess W(x_j) (1 - cos q .
/// x_j)`, and changes the density by `i m g(q) . u`, `g(q) = sum_j sin(q .
/// x_j) grad W(x_j)`. The equation of state (or the pressure solve) stiffens
/// only the direction of `g`; across it the wave grows at `sqrt(2 p m |M|
/// / rho^2)` if `M` is negative there. The result is the minimum over a
/// grid of `q` in `(0, pi / dx]^D` (the eigenvalues are even in each
/// component), `q = 0` excluded, of the smallest eigenvalue of `M` on the
/// plane normal to `g` (all of `M` where `g` vanishes). `Hess W = W'' r r^T
/// / r^2 + (W' / r) (I - r r^T / r^2)`, with `W''` a central difference of
/// `W'` (relative step 1e-5 of the support).
///
/// Measured on the tanks: Wendland C2 in 2D at h/dx = 1.5 is unstable
/// (-4.1e-3 here; a shear of columns grows at 2.2/s at H/dx = 20 under
/// `wcsph`), at 1.39 stable (+2.8e-6; the tank stays below 3e-4 sqrt(g H)
/// to t = 10), as at 1.0 and 2.0; the 2D window there is 1.38-1.39 on
/// this grid (1.37-1.40 on a coarser one). In 3D 1.3 is unstable (-3.4e-2;
/// the tank moves at 5-7.6e-2 sqrt(g H) by t = 1 at H/dx = 20), 1.39-1.46
/// stable. Cost: O(q grid x neighbours): 48^2 x 28 in 2D at h/dx = 1.5,
/// 20^3 x 80 in 3D at 1.3 (milliseconds, once per call).
pub fn lattice_shear_stiffness<const D: usize>(kernel: &FixedKernel, dx: f64) -> f64 {
    let nodes = WaveNodes::<D>::new(kernel, dx);
    if nodes.nodes.is_empty() {
        return 0.0;
    }
    let scale = nodes.scale;
    let per_axis: usize = if D <= 2 { 48 } else { 20 };
    let step = std::f64::consts::PI / dx / (per_axis - 1) as f64;
    (1..per_axis.pow(D as u32))
        .map(|m| {
            let q = digits::<D>(m, per_axis).map(|k| k as f64 * step);
            let (mut mq, g) = nodes.response(q);
            // Project out g and put a large eigenvalue along it.
            let gn = g.iter().map(|v| v * v).sum::<f64>().sqrt();
            if gn > 1e-9 * scale * dx {
                let e = g.map(|v| v / gn);
                // P M P with P = I - e e^T, M symmetric: M - e (M e)^T -
                // (M e) e^T + (e . M e) e e^T.
                let me: [f64; D] =
                    std::array::from_fn(|a| mq[a].iter().zip(&e).map(|(m, v)| m * v).sum());
                let eme: f64 = e.iter().zip(&me).map(|(v, w)| v * w).sum();
                let big = 1e3 * scale;
                let pm: [[f64; D]; D] = std::array::from_fn(|a| {
                    std::array::from_fn(|b| {
                        mq[a][b] - e[a] * me[b] - me[a] * e[b] + (eme + big) * e[a] * e[b]
                    })
                });
                mq = pm;
            }
            min_eigenvalue(mq) / scale
        })
        .fold(f64::INFINITY, f64::min)
}

type WaveNode<const D: usize> = ([f64; D], [[f64; D]; D], [f64; D]);

/// The lattice nodes of [`lattice_shear_stiffness`] with their `Hess W`
/// and `grad W`, and the scale `sum_j |F(x_j)|`.
struct WaveNodes<const D: usize> {
    /// Offset `x_j`, `Hess W(x_j)`, `grad W(x_j)`.
    nodes: Vec<WaveNode<D>>,
    scale: f64,
}

impl<const D: usize> WaveNodes<D> {
    fn new(kernel: &FixedKernel, dx: f64) -> Self {
        let eps = 1e-5 * kernel.radius();
        // dW/dr from the gradient factor F = W'(r) / r.
        let dw = |r: f64| kernel.w_and_grad(r).1 * r;
        let mut nodes = Vec::new();
        let mut scale = 0.0;
        for_lattice_neighbours::<D>(kernel, dx, |x| {
            let r = x.iter().map(|v| v * v).sum::<f64>().sqrt();
            let f = kernel.w_and_grad(r).1;
            let d2 = (dw(r + eps) - dw(r - eps)) / (2.0 * eps);
            let hess = std::array::from_fn(|a| {
                std::array::from_fn(|b| {
                    let e = x[a] * x[b] / (r * r);
                    d2 * e + f * (f64::from(u8::from(a == b)) - e)
                })
            });
            scale += f.abs();
            nodes.push((x, hess, x.map(|v| f * v)));
        });
        WaveNodes { nodes, scale }
    }

    /// `M(q) = sum_j Hess W(x_j) (1 - cos q . x_j)` and `g(q) = sum_j
    /// sin(q . x_j) grad W(x_j)`.
    fn response(&self, q: [f64; D]) -> ([[f64; D]; D], [f64; D]) {
        let mut mq = [[0.0; D]; D];
        let mut g = [0.0; D];
        for (x, hess, grad) in &self.nodes {
            let phase: f64 = (0..D).map(|a| q[a] * x[a]).sum();
            let (s, c) = phase.sin_cos();
            for a in 0..D {
                g[a] += s * grad[a];
                for b in 0..D {
                    mq[a][b] += (1.0 - c) * hess[a][b];
                }
            }
        }
        (mq, g)
    }
}

/// Smallest eigenvalue of a symmetric `D x D` matrix (cyclic Jacobi
/// rotations to convergence).
fn min_eigenvalue<const D: usize>(mut a: [[f64; D]; D]) -> f64 {
    for _ in 0..50 {
        let off: f64 = (0..D)
            .flat_map(|i| (0..D).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        let diag: f64 = (0..D).map(|i| a[i][i] * a[i][i]).sum();
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..D {
            for q in p + 1..D {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (lo, hi) = a.split_at_mut(q);
                for (x, y) in lo[p].iter_mut().zip(hi[0].iter_mut()) {
                    let (apk, aqk) = (*x, *y);
                    *x = c * apk - s * aqk;
                    *y = s * apk + c * aqk;
                }
            }
        }
    }
    (0..D).map(|i| a[i][i]).fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::sph_kernels::KernelKind;

    /// The SPH gradient `sum_j V (p_0 + p_j) grad W_0j` of `p = 3 + x_a` at
    /// the centre of a block of lattice nodes, by brute force over every
    /// node of the block (`V` the inverse of the brute-force kernel sum),
    /// against [`lattice_gradient_moment`] along each axis.
    fn brute_force_gradient_moment<const D: usize>(
        kernel: &FixedKernel,
        dx: f64,
        axis: usize,
    ) -> [f64; D] {
        let m = (kernel.radius() / dx).ceil() as i64 + 2;
        let span = (2 * m + 1) as usize;
        let nodes: Vec<[f64; D]> = (0..span.pow(D as u32))
            .map(|c| digits::<D>(c, span).map(|k| (k as i64 - m) as f64 * dx))
            .collect();
        let r = |x: &[f64; D]| x.iter().map(|v| v * v).sum::<f64>().sqrt();
        let volume = 1.0 / nodes.iter().map(|x| kernel.w(r(x))).sum::<f64>();
        let p = |x: &[f64; D]| 3.0 + x[axis];
        let mut grad = [0.0; D];
        for x in nodes.iter().filter(|x| r(x) > 0.0) {
            // grad_0 W_0j = f (x_0 - x_j) = -f x_j.
            let (_, f) = kernel.w_and_grad(r(x));
            for a in 0..D {
                grad[a] += volume * (p(&[0.0; D]) + p(x)) * (-f * x[a]);
            }
        }
        grad
    }

    #[test]
    fn lattice_gradient_moment_matches_brute_force() {
        for kind in [KernelKind::WendlandC2, KernelKind::CubicSpline] {
            for ratio in [1.2, 1.3, 1.5, 2.0] {
                let k2 = FixedKernel::new(kind, 2, ratio * 0.05);
                let c2 = lattice_gradient_moment::<2>(&k2, 0.05);
                for axis in 0..2 {
                    let g = brute_force_gradient_moment::<2>(&k2, 0.05, axis);
                    for (a, v) in g.iter().enumerate() {
                        let want = if a == axis { c2 } else { 0.0 };
                        assert!(
                            (v - want).abs() < 1e-12,
                            "{kind:?} {ratio} 2D axis {axis}: {g:?} against {c2}"
                        );
                    }
                }
                let k3 = FixedKernel::new(kind, 3, ratio * 0.1);
                let c3 = lattice_gradient_moment::<3>(&k3, 0.1);
                let g = brute_force_gradient_moment::<3>(&k3, 0.1, 2);
                assert!(
                    (g[2] - c3).abs() < 1e-12 && g[0].abs() < 1e-12,
                    "{kind:?} {ratio} 3D: {g:?} against {c3}"
                );
                eprintln!("{kind:?} h/dx = {ratio}: gradient moment 2D {c2:.4}, 3D {c3:.4}");
            }
        }
        let c =
            lattice_gradient_moment::<2>(&FixedKernel::new(KernelKind::WendlandC2, 2, 1.5), 1.0);
        assert!((c - 0.9923).abs() < 1e-4, "Wendland C2, h/dx = 1.5: {c}");
    }

    #[test]
    fn min_eigenvalue_of_small_symmetric_matrices() {
        assert!((min_eigenvalue([[2.0, 1.0], [1.0, 2.0]]) - 1.0).abs() < 1e-14);
        // Eigenvalues 1, 2, 4 of diag(1, 2, 4) rotated.
        let (c, s) = (0.6f64, 0.8f64);
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let d = [1.0, 2.0, 4.0];
        let mut a = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    a[i][j] += r[i][k] * d[k] * r[j][k];
                }
            }
        }
        a = [a[2], a[0], a[1]].map(|row| [row[2], row[0], row[1]]);
        assert!((min_eigenvalue(a) - 1.0).abs() < 1e-12, "{a:?}");
    }

    /// [`WaveNodes::response`] against a displaced periodic lattice by
    /// brute force: 24 x 24 nodes of spacing 1, each moved by `eps t cos(q
    /// . x_j)` with `q` a wave of the box and `t` normal to `g(q)`. The
    /// force `-sum_j grad W(x_0 - x_j)` on the node at the origin changes
    /// by `-eps M(q) t` (central difference in `eps`), and the summation
    /// density of a node a quarter wave on (`sin q . x = 1`) by `eps g . t
    /// = 0`, where a displacement along `g` changes it by `eps |g|` in
    /// magnitude.
    #[test]
    fn wave_response_matches_a_displaced_lattice() {
        let n = 24usize;
        let kernel = FixedKernel::new(KernelKind::WendlandC2, 2, 1.5);
        let nodes = WaveNodes::<2>::new(&kernel, 1.0);
        let wrap = |d: f64| d - n as f64 * (d / n as f64).round();
        let mut quarter = 0;
        for (k1, k2) in [(3usize, 1usize), (5, 2), (6, 0), (12, 12), (4, 9)] {
            let tau = 2.0 * std::f64::consts::PI / n as f64;
            let q = [tau * k1 as f64, tau * k2 as f64];
            let (m, g) = nodes.response(q);
            let gn = g[0].hypot(g[1]);
            let t = if gn > 1e-12 {
                [-g[1] / gn, g[0] / gn]
            } else {
                [1.0, 0.0]
            };
            let eps = 1e-5;
            let moved = |e: f64, dir: [f64; 2]| -> Vec<[f64; 2]> {
                (0..n * n)
                    .map(|c| {
                        let x = [(c % n) as f64, (c / n) as f64];
                        let a = e * (q[0] * x[0] + q[1] * x[1]).cos();
                        [x[0] + a * dir[0], x[1] + a * dir[1]]
                    })
                    .collect()
            };
            let force = |pts: &[[f64; 2]], i: usize| -> [f64; 2] {
                let mut f = [0.0; 2];
                // The node itself adds nothing: F(0) = 0.
                for p in pts {
                    let d = [wrap(pts[i][0] - p[0]), wrap(pts[i][1] - p[1])];
                    let (_, fr) = kernel.w_and_grad(d[0].hypot(d[1]));
                    f[0] -= fr * d[0];
                    f[1] -= fr * d[1];
                }
                f
            };
            let density = |pts: &[[f64; 2]], i: usize| -> f64 {
                pts.iter()
                    .map(|p| kernel.w(wrap(pts[i][0] - p[0]).hypot(wrap(pts[i][1] - p[1]))))
                    .sum()
            };
            let (plus, minus) = (moved(eps, t), moved(-eps, t));
            let (fp, fm) = (force(&plus, 0), force(&minus, 0));
            for a in 0..2 {
                let brute = (fp[a] - fm[a]) / (2.0 * eps);
                let want = -(m[a][0] * t[0] + m[a][1] * t[1]);
                assert!(
                    (brute - want).abs() < 1e-6 * nodes.scale,
                    "q {q:?} axis {a}: brute force {brute:e}, M t {want:e}"
                );
            }
            // A node with k . x = n / 4 (mod n), q . x = pi / 2 (mod 2 pi),
            // if the wave has one (all but (12, 12)).
            if let Some(i) = (0..n * n).find(|&c| (k1 * (c % n) + k2 * (c / n)) % n == n / 4) {
                quarter += 1;
                let rate = (density(&plus, i) - density(&minus, i)) / (2.0 * eps);
                let along = [g[0] / gn, g[1] / gn];
                let rate_g = (density(&moved(eps, along), i) - density(&moved(-eps, along), i))
                    / (2.0 * eps);
                assert!(
                    (rate_g.abs() - gn).abs() < 1e-6 * gn,
                    "q {q:?}: {rate_g} against |g| {gn}"
                );
                assert!(
                    rate.abs() < 1e-8 * gn,
                    "q {q:?}: density rate {rate:e} across g"
                );
            }
        }
        assert_eq!(quarter, 4, "waves with a node a quarter wave on");
    }
}
