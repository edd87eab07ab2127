//! Divergence-free SPH (Bender & Koschier 2015, "Divergence-free smoothed
//! particle hydrodynamics", SCA; 2017, "Divergence-free SPH for
//! incompressible and viscous fluids", IEEE TVCG 23:1193): the pressure
//! solves of `method.pressure = "dfsph"`.
//!
//! A step (the order of the 2017 paper, Algorithm 1):
//!
//! ```text
//! v*   = v + dt a_np                       non-pressure forces (gravity, Morris, Monaghan AV)
//! v*  -= dt sum_j m (k_i/rho_i + k_j/rho_j) grad W_ij   constant-density solve (k)
//! x   += dt v*
//! neighbours; rho_i = sum_j m W_ij; alpha_i            once per step
//! v*  -= dt sum_j m (kv_i/rho_i + kv_j/rho_j) grad W_ij  divergence-free solve (kv)
//! v    = v*; a_np for the next step
//! ```
//!
//! with the stiffness factor (the inverse Jacobi diagonal)
//! `alpha_i = 1 / (|sum_j m grad W_ij|^2 + sum_{j fluid} |m grad W_ij|^2)`
//! and the Jacobi increments
//!
//! ```text
//! density:     dk_i  = rho_i alpha_i (rho*_i - rho0) / dt^2,  rho*_i = rho_i + dt Drho_i/Dt
//! divergence:  dkv_i = rho_i alpha_i (Drho_i/Dt) / dt,        Drho_i/Dt = sum_j m (v*_i - v*_j) . grad W_ij
//! ```
//!
//! `k_i = p_i / rho_i` is a pressure over density, independent of `dt`, so
//! both solves warm-start from the previous step's `k` and `kv` unscaled,
//! and the pressure field reported is `p = rho (k + kv)`. The iterations
//! (`Settings::iteration`) are by default Chebyshev-accelerated Jacobi
//! ([`Iteration::Chebyshev`]): each update is a weighted sum of the Jacobi
//! increment above and the previous update, the weights those of the
//! Chebyshev polynomials on the spectral interval [`spectral_bounds`]
//! (0.1 to 5 in 2D, 0.1 to 6 in 3D). The operator over its Jacobi
//! diagonal has eigenvalues up to about 4 in 2D and 5 in 3D, so plain
//! Jacobi diverges and needs the relaxation [`relaxation`] (0.5 in 2D, 0.3
//! in 3D; [`Iteration::Jacobi`]), which leaves the smooth modes to converge
//! slowly: on the 3D dam break at 1e4 particles the relaxed Jacobi took
//! 19.6 density iterations per step, the Chebyshev one 5.1. Conjugate
//! gradients on the active set were tried: the projection needs the active
//! set to grow from the bottom layer up within a solve, and restarting
//! conjugate gradients on each set left most of the column with negative
//! pressures and diverged. With a free surface the iterations are
//! projected: `k_i` and `kv_i` stay >= 0, so a particle without pressure
//! may expand; the residual counts `rho*_i - rho0` where `k_i > 0` or
//! `rho*_i > rho0`. The divergence solve skips particles with fewer than
//! 60 % of a full support's neighbours (Bender & Koschier skip those below
//! 20 in 3D).
//!
//! Stopping: the density solve when the mean residual over the fluid is
//! below `density_tolerance * rho0` (at least two iterations), the
//! divergence solve when the mean `|Drho/Dt| / rho0` over the fluid is
//! below `divergence_tolerance`, a rate in 1/s (at least one iteration;
//! the default 0.1/s is 0.1 % of density per step at dt = 0.01, the
//! per-step tolerance of Bender & Koschier); both stop at their caps.
//!
//! Walls: the dummy particles of Adami et al. (2012) are static
//! contributors. They add `m W_ib` to the density and `m grad W_ib . v_i`
//! to its rate (`v_b = 0`), with the fluid's mass `m = rho0 V`: inside a
//! filled lattice of dummy particles Akinci et al.'s (2012) boundary
//! volume `1 / sum_b' W_bb'` is the lattice volume `V` (the formula itself
//! would count the fluid half of the innermost layer's support as missing
//! and double its volume). Their pressure is Adami's extrapolation from
//! the fluid, in `k` units `k_b = sum_f (k_f + g . (x_b - x_f)) W_bf /
//! sum_f W_bf` (without `g` in the divergence solve), recomputed at every
//! iteration ([`wall_kappa`]), and enters the symmetric pressure force as
//! `k_i / rho_i + k_b / rho0`. Mirroring the particle's own pressure onto
//! the wall (`p_b = p_i`) was tried first: it gives a near-wall particle
//! no pressure gradient along the wall, so the column slid down the side
//! walls, and its local term let an odd-even pressure mode grow along
//! them. The no-slip velocity of the viscous term is Adami's
//! ([`super::adami2012_walls::no_slip_velocity`]).
//!
//! Cost per solver iteration: two sweeps over the fluid's neighbour pairs
//! (the velocity update, about 12 flops per pair, and the density rate,
//! about 12), both reading the stored gradient factors of [`Pairs`] (12
//! bytes per pair: index and factor) and gathering the neighbours'
//! positions and `k / rho` or velocities (local after the cell sort), one
//! sweep over the walls' pairs (their pressure, about 8 flops), and O(N)
//! besides; per step, one sweep that stores the pairs' kernel values and
//! gradient factors (one square root and one kernel evaluation per pair),
//! one more for `rho` and `alpha` and one for the non-pressure forces,
//! plus the neighbour search.
//! Nothing is allocated: every buffer lives in [`Buffers`] and [`Pairs`].
use rayon::prelude::*;

use crate::core::neighbours::{CellList, NeighbourList};
use crate::core::sph_kernels::FixedKernel;

/// Jacobi relaxation: `alpha_i` is the diagonal of the double-summation
/// pressure operator, whose spectrum relative to it reaches 2 already for
/// the `(-1/4, 0, 1/2, 0, -1/4)` stencil of the 1D analogue and exceeds it
/// on particles: unrelaxed (the papers' 1) and at 0.8 the hydrostatic tank
/// diverged once a solve ran past a few iterations; 0.5 converges. The 3D
/// support holds more neighbours and a wider spectrum: the 3D dam break
/// diverged at 0.5 and converges at 0.35 and 0.25; 0.3 is used.
pub fn relaxation(dim: usize) -> f64 {
    if dim <= 2 {
        0.5
    } else {
        0.3
    }
}

/// Chebyshev interval `(lo, hi)` of the spectrum of `A / diag(A)` (the
/// operator from `k` to the density change, over its Jacobi diagonal
/// `1 / (rho_i alpha_i)`), on which [`Iteration::Chebyshev`] tunes its
/// weights. A mode converges while its eigenvalue is inside `(0, hi +
/// lo)`, so `hi` bounds the spectrum: 2D diverged at `hi` = 3 and 3.5
/// (Jacobi at 0.8, `2 / 0.8` = 2.5, did too) and converges at 4 and 5; 3D
/// diverged at 4 and converges at 5 and 6 (Jacobi: at 0.35, 5.7). `lo` is
/// the smallest eigenvalue the warm-started residual excites much: in 3D at
/// `hi` = 6 the dam break at 1e4 particles took 5.1 density iterations per
/// step at `lo` = 0.1, 5.9 at 0.2 and 7.3 at 0.3 (5e4: 7.5, 12.1, 11.6);
/// in 2D at `hi` = 5 the tank took 7.0 at 0.1 and 8.0 at 0.2.
pub fn spectral_bounds(dim: usize) -> (f64, f64) {
    if dim <= 2 {
        (0.1, 5.0)
    } else {
        (0.1, 6.0)
    }
}

/// Settings of the two solves (`[method]` keys of `dfsph`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Mean relative density error the density solve iterates down to.
    pub density_tolerance: f64,
    /// Mean relative density change rate (1/s) the divergence solve
    /// iterates down to.
    pub divergence_tolerance: f64,
    /// Iteration cap of the density solve.
    pub max_iterations: usize,
    /// Iteration cap of the divergence solve.
    pub max_divergence_iterations: usize,
    /// The iteration of both solves.
    pub iteration: Iteration,
}

/// The iteration of the pressure solves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Iteration {
    /// Projected Jacobi accelerated by Chebyshev polynomials on the
    /// spectral interval of [`spectral_bounds`].
    #[default]
    Chebyshev,
    /// Projected Jacobi relaxed by [`relaxation`] (the papers' iteration).
    Jacobi,
}

/// Constants of the step.
#[derive(Debug, Clone, Copy)]
pub struct Physics<const D: usize> {
    /// Particle mass (fluid and walls).
    pub m: f64,
    /// Rest density.
    pub rho0: f64,
    /// Kinematic viscosity (Morris).
    pub nu: f64,
    /// Monaghan artificial viscosity coefficient.
    pub alpha: f64,
    /// Signal speed of the artificial viscosity.
    pub c_av: f64,
    /// Body acceleration.
    pub g: [f64; D],
    /// Whether a free surface exists: pressures are clamped at 0.
    pub free_surface: bool,
    /// Fewest neighbours (self included) of a particle in the divergence
    /// solve.
    pub min_neighbours: usize,
    /// Number of fluid particles (the means of the residuals).
    pub n_fluid: usize,
}

/// The pairs inside the kernel support with their kernel values, built
/// once per step from the neighbour lists ([`Pairs::build`]) and read by
/// every sweep of the step (densities, both solves' iterations, forces):
/// the square root and the kernel polynomial are evaluated once per pair
/// and step instead of once per pair and sweep. Compressed rows in the
/// order of the neighbour lists (so sums keep their order). Storing the
/// gradient vectors too (24 more bytes per pair in 3D) was measured
/// slower than recomputing `x_i - x_j` from the (cell-sorted, local)
/// positions: the sweeps are bound by memory traffic.
#[derive(Debug, Default)]
pub struct Pairs {
    start: Vec<u32>,
    j: Vec<u32>,
    w: Vec<f64>,
    f: Vec<f64>,
}

impl Pairs {
    /// Keeps the pairs of `nl` with `r_ij` inside the support of `kernel`
    /// and stores `W_ij` and the gradient factor `F_ij` (`grad W_ij = F_ij
    /// (x_i - x_j)`). Two parallel passes: a count (one distance per pair)
    /// and a fill (one distance, one square root and one kernel evaluation
    /// per pair); 20 bytes per pair. No allocation once sized.
    pub fn build<const D: usize>(
        &mut self,
        pos: &[Vec<f64>; D],
        nl: &NeighbourList,
        cells: &CellList<D>,
        kernel: FixedKernel,
    ) {
        let np = pos[0].len();
        let r2max = kernel.radius() * kernel.radius();
        let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| pos[a][i]) };
        let r2 = |xi: &[f64; D], j: usize| -> f64 {
            cells.delta(xi, &point(j)).iter().map(|x| x * x).sum()
        };
        self.start.resize(np + 1, 0);
        self.start[0] = 0;
        self.start[1..]
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, n)| {
                let xi = point(i);
                *n = nl
                    .of(i)
                    .iter()
                    .filter(|&&j| j as usize != i && r2(&xi, j as usize) < r2max)
                    .count() as u32;
            });
        for i in 0..np {
            self.start[i + 1] += self.start[i];
        }
        let total = self.start[np] as usize;
        self.j.resize(total, 0);
        self.w.resize(total, 0.0);
        self.f.resize(total, 0.0);
        let out = RowsOut(
            self.j.as_mut_ptr(),
            self.w.as_mut_ptr(),
            self.f.as_mut_ptr(),
        );
        let start = &self.start;
        (0..np).into_par_iter().for_each(|i| {
            let xi = point(i);
            let mut k = start[i] as usize;
            for &j in nl.of(i) {
                let r2 = r2(&xi, j as usize);
                if j as usize == i || r2 >= r2max {
                    continue;
                }
                let (w, f) = kernel.w_and_grad(r2.sqrt());
                // SAFETY: row i owns entries [start[i], start[i + 1]), which
                // the count pass sized to exactly these pairs.
                unsafe { out.write(k, j, w, f) };
                k += 1;
            }
        });
    }

    /// Number of pairs (each counted from both sides).
    pub fn len(&self) -> usize {
        self.j.len()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.j.is_empty()
    }
}

/// The outputs of [`Pairs::build`], shared by its threads, which write
/// disjoint rows.
#[derive(Clone, Copy)]
struct RowsOut(*mut u32, *mut f64, *mut f64);
// SAFETY: used only to write disjoint rows from different threads.
unsafe impl Send for RowsOut {}
unsafe impl Sync for RowsOut {}

impl RowsOut {
    /// # Safety
    /// `k` is in bounds and no other thread writes entry `k`.
    #[inline]
    unsafe fn write(self, k: usize, j: u32, w: f64, f: f64) {
        unsafe {
            *self.0.add(k) = j;
            *self.1.add(k) = w;
            *self.2.add(k) = f;
        }
    }
}

/// The particles' geometry for one step.
pub struct Geometry<'a, const D: usize> {
    /// Positions.
    pub pos: &'a [Vec<f64>; D],
    /// 1 for walls.
    pub kind: &'a [u32],
    /// The pairs inside the support, built on `pos`.
    pub pairs: &'a Pairs,
    /// Cells (minimum image).
    pub cells: &'a CellList<D>,
    /// Kernel.
    pub kernel: FixedKernel,
}

impl<const D: usize> Geometry<'_, D> {
    #[inline]
    fn point(&self, i: usize) -> [f64; D] {
        std::array::from_fn(|a| self.pos[a][i])
    }

    /// Calls `f(j, x_i - x_j, W_ij, F_ij)` for the neighbours of `i`
    /// inside the support (`grad W_ij = F_ij (x_i - x_j)`), from the
    /// stored pairs: three subtractions per pair.
    #[inline]
    fn for_pairs(&self, i: usize, mut f: impl FnMut(usize, [f64; D], f64, f64)) {
        let xi = self.point(i);
        let p = self.pairs;
        let (lo, hi) = (p.start[i] as usize, p.start[i + 1] as usize);
        for ((&j, &w), &g) in p.j[lo..hi].iter().zip(&p.w[lo..hi]).zip(&p.f[lo..hi]) {
            let j = j as usize;
            let d = self.cells.delta(&xi, &self.point(j));
            f(j, d, w, g);
        }
    }
}

/// Per-particle buffers of the method, sized once.
#[derive(Debug, Default)]
pub struct Buffers<const D: usize> {
    /// `alpha_i` (0 for walls and isolated particles).
    pub factor: Vec<f64>,
    /// `k_i = p_i / rho_i` of the density solve (accumulated, warm start).
    pub kappa: Vec<f64>,
    /// `kv_i` of the divergence solve (accumulated, warm start).
    pub kappa_v: Vec<f64>,
    /// The increment of the current iteration.
    pub dk: Vec<f64>,
    /// `Drho_i/Dt` of the current velocities.
    pub rate: Vec<f64>,
    /// Velocity change of the current iteration.
    pub dv: Vec<[f64; D]>,
    /// `k_j / rho_j` (fluid) or `kw_b / rho0` (walls) of the current
    /// pressure update.
    pub kr: Vec<f64>,
    /// Wall `k` applied so far in the current solve.
    pub kw: Vec<f64>,
    /// Its change in the current iteration.
    pub dkw: Vec<f64>,
    /// Whether the particle has enough neighbours for the divergence solve.
    pub interior: Vec<bool>,
}

/// What the solves report.
#[derive(Debug, Clone, Copy, Default)]
pub struct SolveReport {
    /// Iterations of the density solve.
    pub iterations: usize,
    /// Its final mean relative density error.
    pub density_error: f64,
    /// Iterations of the divergence solve.
    pub divergence_iterations: usize,
    /// Its final mean relative density change rate (1/s).
    pub divergence_error: f64,
}

impl<const D: usize> Buffers<D> {
    /// Buffers for `n` particles.
    pub fn new(n: usize) -> Self {
        Buffers {
            factor: vec![0.0; n],
            kappa: vec![0.0; n],
            kappa_v: vec![0.0; n],
            dk: vec![0.0; n],
            rate: vec![0.0; n],
            dv: vec![[0.0; D]; n],
            kr: vec![0.0; n],
            kw: vec![0.0; n],
            dkw: vec![0.0; n],
            interior: vec![false; n],
        }
    }

    /// Applies `perm` (a cell sort) to the fields that persist between
    /// steps (the warm starts).
    pub fn permute(&mut self, cells: &CellList<D>, scratch: &mut Vec<f64>) {
        cells.permute(&mut self.kappa, scratch);
        cells.permute(&mut self.kappa_v, scratch);
    }
}

/// Densities `rho_i = sum_j m W_ij` (self, fluid and walls; walls: `rho0`),
/// the factors `alpha_i` and the interior flags. One sweep over the pairs.
pub fn densities_and_factors<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &mut [f64],
    b: &mut Buffers<D>,
) {
    let w0 = g.kernel.w0();
    rho.par_iter_mut()
        .zip(b.factor.par_iter_mut())
        .zip(b.interior.par_iter_mut())
        .enumerate()
        .for_each(|(i, ((r, fac), inside))| {
            if g.kind[i] != 0 {
                (*r, *fac, *inside) = (ph.rho0, 0.0, false);
                return;
            }
            let mut sum_w = w0;
            let mut grad = [0.0; D];
            let mut sq = 0.0;
            let mut count = 1;
            g.for_pairs(i, |j, d, w, f| {
                sum_w += w;
                count += 1;
                let mut g2 = 0.0;
                for k in 0..D {
                    let gk = ph.m * f * d[k];
                    grad[k] += gk;
                    g2 += gk * gk;
                }
                if g.kind[j] == 0 {
                    sq += g2;
                }
            });
            *r = ph.m * sum_w;
            let den: f64 = grad.iter().map(|x| x * x).sum::<f64>() + sq;
            *fac = if den > 1e-12 * ph.rho0 * ph.rho0 / (g.kernel.h() * g.kernel.h()) {
                1.0 / den
            } else {
                0.0
            };
            *inside = count >= ph.min_neighbours;
        });
}

/// `Drho_i/Dt = sum_j m (v_i - v_j) . grad W_ij` (walls at rest) into
/// `rate`, zero for walls. One sweep over the pairs.
pub fn density_rate<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    vel: &[Vec<f64>; D],
    rate: &mut [f64],
) {
    rate.par_iter_mut().enumerate().for_each(|(i, out)| {
        if g.kind[i] != 0 {
            *out = 0.0;
            return;
        }
        let vi: [f64; D] = std::array::from_fn(|a| vel[a][i]);
        let mut s = 0.0;
        g.for_pairs(i, |j, d, _, f| {
            let wall = g.kind[j] != 0;
            let mut dot = 0.0;
            for k in 0..D {
                let vj = if wall { 0.0 } else { vel[k][j] };
                dot += (vi[k] - vj) * d[k];
            }
            s += dot * f;
        });
        *out = ph.m * s;
    });
}

/// Adami's wall pressure in `k` units from the fluid's total `k`:
/// `k_b = sum_f (k_f + g . (x_b - x_f)) W_bf / sum_f W_bf` (without the
/// `g` term when `hydrostatic` is false; clamped at 0 with a free
/// surface). Writes the change since the last call into `dkw` and keeps
/// the value in `applied` (zero it at the start of a solve), so that the
/// velocity updates stay exact increments. One sweep over the walls'
/// neighbour lists.
pub fn wall_kappa<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    k: &[f64],
    hydrostatic: bool,
    applied: &mut [f64],
    dkw: &mut [f64],
) {
    applied
        .par_iter_mut()
        .zip(dkw.par_iter_mut())
        .enumerate()
        .for_each(|(i, (ap, d))| {
            if g.kind[i] == 0 {
                *d = 0.0;
                return;
            }
            let (mut sw, mut sk) = (0.0, 0.0);
            g.for_pairs(i, |j, dx, w, _| {
                if g.kind[j] != 0 || w == 0.0 {
                    return;
                }
                let gd: f64 = if hydrostatic {
                    (0..D).map(|a| ph.g[a] * dx[a]).sum()
                } else {
                    0.0
                };
                sw += w;
                sk += w * (k[j] + gd);
            });
            let mut kb = if sw > 0.0 { sk / sw } else { 0.0 };
            if ph.free_surface {
                kb = kb.max(0.0);
            }
            *d = kb - *ap;
            *ap = kb;
        });
}

/// `v_i -= dt [sum_j m (k_i/rho_i + k_j/rho_j) grad W_ij + sum_b m (k_i/rho_i + kw_b/rho0) grad W_ib]`
/// for the fluid, `k` for the fluid and `kw` for the walls (totals or
/// increments). One sweep over the pairs, then one O(N) pass per axis.
#[allow(clippy::too_many_arguments)]
pub fn apply_pressure<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    k: &[f64],
    kw: &[f64],
    dt: f64,
    kr: &mut [f64],
    dv: &mut [[f64; D]],
    vel: &mut [Vec<f64>; D],
) {
    // k_j / rho_j of the fluid, kw_b / rho0 of the walls: one O(N) pass,
    // so that the pair loop has no branch.
    kr.par_iter_mut().enumerate().for_each(|(j, q)| {
        *q = if g.kind[j] == 0 {
            k[j] / rho[j]
        } else {
            kw[j] / ph.rho0
        };
    });
    pressure_change(g, ph, kr, dt, dv);
    for (ax, v) in vel.iter_mut().enumerate() {
        v.par_iter_mut()
            .zip(dv.par_iter())
            .for_each(|(v, d)| *v += d[ax]);
    }
}

/// `dv_i = -dt sum_j m (kr_i + kr_j) grad W_ij` for the fluid (walls: 0),
/// `kr` in `k / rho` units for every particle. One sweep over the pairs,
/// about 10 flops per pair.
fn pressure_change<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    kr: &[f64],
    dt: f64,
    dv: &mut [[f64; D]],
) {
    dv.par_iter_mut().enumerate().for_each(|(i, out)| {
        *out = [0.0; D];
        if g.kind[i] != 0 {
            return;
        }
        let ki = kr[i];
        let mut a = [0.0; D];
        g.for_pairs(i, |j, d, _, f| {
            let s = (ki + kr[j]) * f;
            for x in 0..D {
                a[x] += s * d[x];
            }
        });
        let c = -dt * ph.m;
        *out = std::array::from_fn(|x| c * a[x]);
    });
}

/// One projected update of `kappa` from the per-particle target `err_i`:
/// `k_i <- k_i + w_res rho_i alpha_i err_i / scale + w_prev dk_i`
/// (clamped at 0 with a free surface), the increment applied into `dk`
/// (which holds the previous one on entry). O(N).
#[allow(clippy::too_many_arguments)]
fn jacobi_update<const D: usize>(
    kind: &[u32],
    ph: &Physics<D>,
    rho: &[f64],
    factor: &[f64],
    err: &[f64],
    scale: f64,
    (w_res, w_prev): (f64, f64),
    kappa: &mut [f64],
    dk: &mut [f64],
) {
    kappa
        .par_iter_mut()
        .zip(dk.par_iter_mut())
        .enumerate()
        .for_each(|(i, (k, d))| {
            if kind[i] != 0 {
                *d = 0.0;
                return;
            }
            let mut next = *k + w_res * rho[i] * factor[i] * err[i] / scale + w_prev * *d;
            if ph.free_surface {
                next = next.max(0.0);
            }
            *d = next - *k;
            *k = next;
        });
}

/// Mean over the fluid of the residual `|e_i|` where `kappa_i > 0` or
/// `e_i > 0` (free surface), `|e_i|` everywhere otherwise, over `norm`.
fn mean_residual<const D: usize>(
    kind: &[u32],
    ph: &Physics<D>,
    kappa: &[f64],
    err: &[f64],
    n_fluid: usize,
    norm: f64,
) -> f64 {
    let s: f64 = (0..kind.len())
        .into_par_iter()
        .filter(|&i| kind[i] == 0)
        .map(|i| {
            let e = err[i];
            if !ph.free_surface || kappa[i] > 0.0 || e > 0.0 {
                e.abs()
            } else {
                0.0
            }
        })
        .sum();
    s / (n_fluid.max(1) as f64 * norm)
}

/// What a solve drives to zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    /// The predicted density error `rho*_i - rho0` (the constant-density
    /// solve).
    Density,
    /// The density rate `Drho_i/Dt` of the interior particles (the
    /// divergence-free solve).
    Divergence,
}

impl Target {
    /// Scale `s` of the Jacobi increment `rho_i alpha_i e_i / s`.
    fn scale(self, dt: f64) -> f64 {
        match self {
            Target::Density => dt * dt,
            Target::Divergence => dt,
        }
    }

    /// The solve's `k` (`kappa` or `kappa_v`), kept between steps.
    fn kappa<const D: usize>(self, b: &mut Buffers<D>) -> &mut Vec<f64> {
        match self {
            Target::Density => &mut b.kappa,
            Target::Divergence => &mut b.kappa_v,
        }
    }
}

/// The residual `e` of `vel` into `rate`: `rho_i + dt Drho_i/Dt - rho0`
/// (density) or `Drho_i/Dt` of the interior particles, 0 elsewhere
/// (divergence). One sweep over the pairs and O(N).
#[allow(clippy::too_many_arguments)]
fn residual<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    dt: f64,
    target: Target,
    interior: &[bool],
    vel: &[Vec<f64>; D],
    rate: &mut [f64],
) {
    density_rate(g, ph, vel, rate);
    match target {
        Target::Density => rate
            .par_iter_mut()
            .zip(rho.par_iter())
            .for_each(|(r, rh)| *r = rh + dt * *r - ph.rho0),
        Target::Divergence => rate
            .par_iter_mut()
            .zip(interior.par_iter())
            .for_each(|(r, &ok)| {
                if !ok {
                    *r = 0.0;
                }
            }),
    }
}

/// The warm start of a solve: `k` (clamped at 0 with a free surface, 0
/// outside the interior for the divergence) and its wall pressures applied
/// to `vel`, and the residual of the result into `b.rate`. Returns the
/// mean residual. One sweep over the walls' pairs, two over the pairs.
#[allow(clippy::too_many_arguments)]
fn warm_start<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    dt: f64,
    target: Target,
    k: &mut [f64],
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> f64 {
    let inside = &b.interior;
    k.par_iter_mut().enumerate().for_each(|(i, k)| {
        if target == Target::Divergence && !inside[i] {
            *k = 0.0;
        } else if ph.free_surface {
            *k = k.max(0.0);
        }
    });
    let hydrostatic = target == Target::Density;
    b.kw.par_iter_mut().for_each(|k| *k = 0.0);
    wall_kappa(g, ph, k, hydrostatic, &mut b.kw, &mut b.dkw);
    apply_pressure(g, ph, rho, k, &b.dkw, dt, &mut b.kr, &mut b.dv, vel);
    residual(g, ph, rho, dt, target, &b.interior, vel, &mut b.rate);
    mean_residual(g.kind, ph, k, &b.rate, ph.n_fluid, ph.rho0)
}

/// The iterations of a solve from its warm start, until the mean residual
/// `err` is below `tol` (and at least `min_it`) or `max_it`: projected
/// Jacobi, relaxed by [`relaxation`] or, with `chebyshev`, accelerated by
/// the Chebyshev semi-iteration on [`spectral_bounds`] `(lo, hi)` (Saad,
/// "Iterative methods for sparse linear systems", Algorithm 12.1, with
/// the Jacobi increment `rho_i alpha_i e_i / s` as the preconditioned
/// residual):
///
/// ```text
/// theta = (hi + lo) / 2, delta = (hi - lo) / 2, sigma = theta / delta
/// d_0 = z_0 / theta,                                     r_0 = 1 / sigma
/// d_n = r_n r_(n-1) d_(n-1) + (2 r_n / delta) z_n,       r_n = 1 / (2 sigma - r_(n-1))
/// k  <- max(k + d_n, 0);  d_n <- the increment applied
/// ```
///
/// The projection feeds the increment actually applied into the next one,
/// as in Wang's (2015) Chebyshev-accelerated projective dynamics. Cost per
/// iteration: one sweep over the walls' pairs, two over the fluid's pairs,
/// O(N) besides.
#[allow(clippy::too_many_arguments)]
fn iterate<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    dt: f64,
    target: Target,
    (tol, min_it, max_it): (f64, usize, usize),
    mut err: f64,
    chebyshev: bool,
    k: &mut [f64],
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> (usize, f64) {
    let s = target.scale(dt);
    let hydrostatic = target == Target::Density;
    let (lo, hi) = spectral_bounds(D);
    let (theta, delta) = (0.5 * (hi + lo), 0.5 * (hi - lo));
    let sigma = theta / delta;
    let mut rho_k = 1.0 / sigma;
    let mut it = 0;
    while (err > tol || it < min_it) && it < max_it {
        // Weights of the residual's Jacobi increment and of the previous
        // increment.
        let w = if !chebyshev {
            (relaxation(D), 0.0)
        } else if it == 0 {
            (1.0 / theta, 0.0)
        } else {
            let next = 1.0 / (2.0 * sigma - rho_k);
            let w = (2.0 * next / delta, next * rho_k);
            rho_k = next;
            w
        };
        jacobi_update(g.kind, ph, rho, &b.factor, &b.rate, s, w, k, &mut b.dk);
        wall_kappa(g, ph, k, hydrostatic, &mut b.kw, &mut b.dkw);
        apply_pressure(g, ph, rho, &b.dk, &b.dkw, dt, &mut b.kr, &mut b.dv, vel);
        residual(g, ph, rho, dt, target, &b.interior, vel, &mut b.rate);
        err = mean_residual(g.kind, ph, k, &b.rate, ph.n_fluid, ph.rho0);
        it += 1;
    }
    (it, err)
}

/// The constant-density solve on the predicted velocities `vel`: warm
/// start from `b.kappa`, then the iteration of `set` until the mean
/// density error is below the tolerance (at least two iterations) or the
/// cap. Returns (iterations, final mean relative error).
pub fn solve_density<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    set: &Settings,
    rho: &[f64],
    dt: f64,
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> (usize, f64) {
    let stop = (set.density_tolerance, 2, set.max_iterations);
    solve(g, ph, set, rho, dt, Target::Density, stop, b, vel)
}

/// The divergence-free solve on `vel` (after the position update and the
/// new densities and factors): warm start from `b.kappa_v`, then the
/// iteration of `set` until the mean `Drho/Dt / rho0` is below the
/// tolerance (at least one iteration) or the cap. Particles short of
/// neighbours take no part. Returns (iterations, final mean relative rate
/// in 1/s).
pub fn solve_divergence<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    set: &Settings,
    rho: &[f64],
    dt: f64,
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> (usize, f64) {
    let stop = (set.divergence_tolerance, 1, set.max_divergence_iterations);
    solve(g, ph, set, rho, dt, Target::Divergence, stop, b, vel)
}

/// A solve of `target`: warm start from its `k` in `b`, then the iteration
/// of `set` with the stopping rule `stop` ([`iterate`]).
#[allow(clippy::too_many_arguments)]
fn solve<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    set: &Settings,
    rho: &[f64],
    dt: f64,
    target: Target,
    stop: (f64, usize, usize),
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> (usize, f64) {
    let mut k = std::mem::take(target.kappa(b));
    let err = warm_start(g, ph, rho, dt, target, &mut k, b, vel);
    let chebyshev = set.iteration == Iteration::Chebyshev;
    let out = iterate(g, ph, rho, dt, target, stop, err, chebyshev, &mut k, b, vel);
    *target.kappa(b) = k;
    out
}

/// Non-pressure accelerations of the fluid into `acc` (walls: 0): gravity,
/// Morris laminar viscosity (walls through their no-slip velocity `vw`) and
/// Monaghan's artificial viscosity with signal speed `c_av`, as in
/// [`super::wcsph`]. Returns the largest |acceleration|. One sweep over the
/// pairs.
pub fn non_pressure<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    vel: &[Vec<f64>; D],
    vw: &[Vec<f64>; D],
    rho: &[f64],
    acc: &mut [[f64; D]],
) -> f64 {
    let h = g.kernel.h();
    let eps = 0.01 * h * h;
    acc.par_iter_mut()
        .enumerate()
        .map(|(i, out)| {
            if g.kind[i] != 0 {
                *out = [0.0; D];
                return 0.0;
            }
            let vi: [f64; D] = std::array::from_fn(|a| vel[a][i]);
            let ri = rho[i];
            let mut a = ph.g;
            g.for_pairs(i, |j, d, _, f| {
                let wall = g.kind[j] != 0;
                let rj = rho[j];
                let r2: f64 = d.iter().map(|x| x * x).sum();
                let mut vdx = 0.0;
                let mut vij = [0.0; D];
                for k in 0..D {
                    let vj = if wall { 0.0 } else { vel[k][j] };
                    vdx += (vi[k] - vj) * d[k];
                    vij[k] = vi[k] - if wall { vw[k][j] } else { vj };
                }
                let visc = ph.m * ph.nu * (ri + rj) / (ri * rj) * f;
                let mut av = 0.0;
                if ph.alpha > 0.0 && vdx < 0.0 {
                    let mu = h * vdx / (r2 + eps);
                    let pi_ij = -ph.alpha * ph.c_av * mu / (0.5 * (ri + rj));
                    av = -ph.m * pi_ij * f;
                }
                for k in 0..D {
                    a[k] += av * d[k] + visc * vij[k];
                }
            });
            *out = a;
            a.iter().map(|x| x * x).sum::<f64>()
        })
        .reduce(|| 0.0, f64::max)
        .sqrt()
}

/// `W(0) + sum W(|x|)` over the lattice nodes of spacing `dx` around the
/// origin: the summation density of a full lattice, over `m`.
pub fn lattice_kernel_sum<const D: usize>(kernel: &FixedKernel, dx: f64) -> f64 {
    let n = (kernel.radius() / dx).ceil() as i64;
    let span = 2 * n + 1;
    let total = span.pow(D as u32);
    let mut s = 0.0;
    for m in 0..total {
        let mut mm = m;
        let mut r2 = 0.0;
        for _ in 0..D {
            let k = mm % span - n;
            mm /= span;
            r2 += (k as f64 * dx).powi(2);
        }
        s += kernel.w(r2.sqrt());
    }
    s
}

/// Number of lattice nodes (the centre included) strictly inside the
/// kernel support.
pub fn lattice_neighbours<const D: usize>(kernel: &FixedKernel, dx: f64) -> usize {
    let n = (kernel.radius() / dx).ceil() as i64;
    let span = 2 * n + 1;
    let total = span.pow(D as u32);
    let r2max = kernel.radius() * kernel.radius();
    (0..total)
        .filter(|&m| {
            let mut mm = m;
            let mut r2 = 0.0;
            for _ in 0..D {
                let k = mm % span - n;
                mm /= span;
                r2 += (k as f64 * dx).powi(2);
            }
            r2 < r2max
        })
        .count()
}
