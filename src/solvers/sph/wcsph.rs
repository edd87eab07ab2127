//! Weakly compressible SPH: the rates of the fluid particles.
//!
//! ```text
//! drho_i/dt = sum_j m (v_i - v_j) . grad W_ij                       (continuity)
//!           + delta h c0 sum_j (m / rho_j) psi_ij . grad W_ij        (delta-SPH)
//! dv_i/dt   = -sum_j m (p_i / rho_i^2 + p_j / rho_j^2) grad W_ij     (pressure)
//!           + sum_j m nu (rho_i + rho_j) / (rho_i rho_j) F_ij v_ij  (Morris)
//!           - sum_j m Pi_ij grad W_ij + g                            (Monaghan AV, body force)
//! p = B ((rho / rho0)^7 - 1),  B = rho0 c0^2 / 7                     (Tait)
//! ```
//!
//! `grad W_ij = F_ij (x_i - x_j)`. The pressure force is divided by the
//! kernel gradient's first moment on the initial lattice, `c = -dx^D
//! sum_j x_ja^2 F(x_j)` ([`super::lattice::lattice_gradient_sum`]; 1 in
//! the continuum), so that the lattice's gradient of a linear pressure is
//! exact: a column at rest then holds itself up with the pressure `rho0 g
//! (H - y)` instead of one `1 / c` steeper (Wendland C2: `c` = 0.9974 at
//! h/dx = 1.5, 0.9892 at 1.39, the tank preset's ratio, where the tank's
//! pressure was 0.97 % off without the factor and is 0.26 % with it). A
//! constant factor on every pair keeps the force antisymmetric. The
//! Taylor-Green vortex at t = 2 (50 x 50) moved from 1.35 % to 0.61 %
//! off, the 2D dam break's front from 6.0 % to 6.2 % off Martin & Moyce.
//! The density diffusion is that of
//! Molteni & Colagrossi (2009), `psi_ij = 2 (rho_j - rho_i) (x_j - x_i) /
//! r^2`, between fluid particles only; under gravity with the hydrostatic
//! density removed as in Fourtakas et al. (2019) and DualSPHysics,
//! `rho_j - rho_i -> (rho_j - rho_i) - (rho_j^H - rho_i^H)` with `rho^H`
//! the Tait density of `rho0 g (H_ref - y)` ([`hydrostatic_density`]).
//! The classical term is not zero on a hydrostatic column (it diffuses the
//! density gradient that holds the column up, and more so where walls
//! truncate the sum), and drives a circulation; with `rho^H` removed it
//! vanishes on the hydrostatic state exactly, not only to first order. Walls enter through the
//! pressure and density of [`super::adami2012_walls`] and, in the viscous
//! term, their no-slip velocity. Under a free surface a wall whose
//! extrapolated pressure is negative is dry (its point lies above the
//! hydrostatic extension of the surface, where the mirrored fluid would
//! be vacuum) and is left out of the rates' sums: the particles at the
//! top of a side wall then see what the interior's surface particles see,
//! nothing above them. Shifting keeps the dry walls (leaving them out
//! there too gave 0.45e-3 sqrt(g H) at t = 2 instead of 0.35e-3). With the dry walls' suction in the sums, the top corner
//! particles were pulled up and along the wall and drove a pair of cells
//! along the side walls (hydrostatic tank, H/dx = 20: max speed 3.3e-3
//! sqrt(g H) at t = 2, 5.6e-3 at t = 0.125; without the dry walls
//! 0.35e-3 and 2.2e-3).
//!
//! Particle shifting (Lind et al. 2012): after each step
//! `dr_i = -A h |v_i| dt sum_j V_j (1 + 0.2 (W_ij / W(dx))^4) grad W_ij`,
//! limited to `0.1 dx`, skipped near the free surface (where the position
//! divergence `-sum_j V_j F_ij r^2` is below `0.85 D`), and the fields the
//! particle carries are corrected to first order in the displacement, as
//! Lind et al. do: `v_i += (dr_i . grad) v_i`, `rho_i += dr_i . grad rho_i`,
//! with `grad f_i = sum_j V_j (f_j - f_i) grad W_ij`. Without the
//! correction a shifted particle keeps the velocity of the place it left:
//! the shift then acts as a velocity diffusion and dissipates (the
//! Taylor-Green vortex decays too fast), and it carries its density to a
//! different depth under gravity.
//!
//! Cost: one sweep over the neighbour pairs per rate evaluation (about 30
//! flops, a square root and a division per pair), one more per step for
//! shifting. Both sweeps (and the walls' in [`super::adami2012_walls`])
//! are monomorphised on the kernel shape (`with_shape`), so the kernel
//! inlines into the loop instead of a `match` per pair: on the 3D dam break
//! at 1e4 fluid particles (2 threads, six alternating runs) 4.5-6 % more
//! fluid particle-steps per second. A branch-free version of the rates
//! (the artificial viscosity for every pair, the densities' divisions per
//! particle) was 2 % slower than this one: the approaching pairs' branch
//! and the skip of the pairs outside the support cost less than the
//! divisions they avoid. The pairs of the lists' 5 % skin (about 14 % of
//! them) are skipped before the kernel's square root and division, in
//! the three sweeps (a median 3-6 % more particle-steps per second in 6
//! and 12 alternating runs, on a machine whose runs spread by +-35 %).
use rayon::prelude::*;

use crate::core::neighbours::{CellList, NeighbourList};
use crate::core::sph_kernels::{with_shape, FixedKernel, KernelShape};

/// Constants of the rates.
#[derive(Debug, Clone, Copy)]
pub struct Physics<const D: usize> {
    /// Particle mass.
    pub m: f64,
    /// Reference density.
    pub rho0: f64,
    /// Speed of sound.
    pub c0: f64,
    /// Kinematic viscosity.
    pub nu: f64,
    /// Monaghan artificial viscosity coefficient.
    pub alpha: f64,
    /// Density diffusion coefficient (0: off).
    pub delta: f64,
    /// Body acceleration.
    pub g: [f64; D],
    /// Whether the density diffusion removes the hydrostatic density
    /// `rho_h` of [`State::rho_h`] (free-surface presets under gravity).
    pub hydrostatic: bool,
    /// Free-surface presets (pressure 0 at the surface): walls whose
    /// extrapolated pressure is negative (dry, above the free surface) are
    /// left out of the rates. Off for closed boxes, where a negative
    /// pressure is no sign of a surface.
    pub free_surface: bool,
    /// Factor of the pressure force: `1 / c`, `c = -dx^D sum_j x_ja^2
    /// F(x_j)` the first moment of the kernel gradient on the initial
    /// lattice (1 in the continuum).
    pub pressure_gradient_scale: f64,
}

/// The hydrostatic density `rho0 ((p_h / B) + 1)^(1/7)` of the Tait
/// equation at the hydrostatic pressure `p_h = rho0 g (h_ref - y)` (`g`
/// the magnitude of the vertical acceleration, `h_ref` the height of the
/// free surface at rest), below which the density diffusion leaves the
/// density alone.
pub fn hydrostatic_density(rho0: f64, tait_b: f64, g: f64, h_ref: f64, y: f64) -> f64 {
    rho0 * (rho0 * g * (h_ref - y) / tait_b + 1.0)
        .max(1e-6)
        .powf(1.0 / 7.0)
}

/// What a rate evaluation reads.
pub struct State<'a, const D: usize> {
    /// Positions.
    pub pos: &'a [Vec<f64>; D],
    /// Velocities.
    pub vel: &'a [Vec<f64>; D],
    /// No-slip velocities (walls) / velocities (fluid).
    pub vw: &'a [Vec<f64>; D],
    /// Densities (walls: extrapolated).
    pub rho: &'a [f64],
    /// Pressures (walls: extrapolated).
    pub p: &'a [f64],
    /// Hydrostatic densities (read by the density diffusion when
    /// [`Physics::hydrostatic`]; may be empty otherwise).
    pub rho_h: &'a [f64],
    /// 1 for walls.
    pub kind: &'a [u32],
    /// Neighbours.
    pub nl: &'a NeighbourList,
    /// Cells (minimum image).
    pub cells: &'a CellList<D>,
    /// Kernel.
    pub kernel: FixedKernel,
}

/// Writes `dv/dt` into `acc` and `drho/dt` into `drho` (zero for walls).
/// Returns the largest |acceleration| over the fluid.
pub fn rates<const D: usize>(
    s: &State<D>,
    ph: &Physics<D>,
    acc: &mut [[f64; D]],
    drho: &mut [f64],
) -> f64 {
    with_shape!(s.kernel.kind(), S => rates_with::<S, D>(s, ph, acc, drho))
}

/// [`rates`] for the kernel shape `S` (the kernel inlined into the loop).
fn rates_with<S: KernelShape, const D: usize>(
    s: &State<D>,
    ph: &Physics<D>,
    acc: &mut [[f64; D]],
    drho: &mut [f64],
) -> f64 {
    let h = s.kernel.h();
    let eps = 0.01 * h * h;
    let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| s.pos[a][i]) };
    let rr = s.kernel.radius() * s.kernel.radius();
    let vel = |i: usize| -> [f64; D] { std::array::from_fn(|a| s.vel[a][i]) };
    let velw = |i: usize| -> [f64; D] { std::array::from_fn(|a| s.vw[a][i]) };
    drho.par_iter_mut()
        .zip(acc.par_iter_mut())
        .enumerate()
        .map(|(i, (dr, acc))| {
            if s.kind[i] != 0 {
                *dr = 0.0;
                *acc = [0.0; D];
                return 0.0;
            }
            let (xi, vi) = (point(i), vel(i));
            let (ri, pi) = (s.rho[i], s.p[i]);
            let pri = pi / (ri * ri);
            let mut a = ph.g;
            let mut d = 0.0;
            let mut diff = 0.0;
            for &j in s.nl.of(i) {
                let j = j as usize;
                let dx = s.cells.delta(&xi, &point(j));
                let r2: f64 = dx.iter().map(|x| x * x).sum();
                // The lists' skin: no kernel evaluation outside the support.
                if r2 >= rr {
                    continue;
                }
                let (_, f) = s.kernel.w_and_grad_of::<S>(r2);
                if f == 0.0 {
                    continue;
                }
                let wall = s.kind[j] != 0;
                // A dry wall (free surface, extrapolated pressure below the
                // surface's 0) stands for the vacuum above the fluid: left
                // out, as the interior's surface particles have no
                // neighbours above them.
                if wall && ph.free_surface && s.p[j] < 0.0 {
                    continue;
                }
                let vj = vel(j);
                let (rj, pj) = (s.rho[j], s.p[j]);
                let mut vdotg = 0.0;
                let mut vdx = 0.0;
                for k in 0..D {
                    let vij = vi[k] - vj[k];
                    vdotg += vij * f * dx[k];
                    vdx += vij * dx[k];
                }
                d += ph.m * vdotg;
                if !wall && ph.delta > 0.0 {
                    let mut drh = rj - ri;
                    if ph.hydrostatic {
                        drh -= s.rho_h[j] - s.rho_h[i];
                    }
                    diff += ph.m / rj * 2.0 * drh * (-f);
                }
                let mut press = -ph.m * ph.pressure_gradient_scale * (pri + pj / (rj * rj)) * f;
                if ph.alpha > 0.0 && vdx < 0.0 {
                    let mu = h * vdx / (r2 + eps);
                    let pi_ij = -ph.alpha * ph.c0 * mu / (0.5 * (ri + rj));
                    press -= ph.m * pi_ij * f;
                }
                // x_ij . grad W_ij / r^2 = F_ij, finite at r = 0: no
                // regularisation (Morris's 0.01 h^2 would weaken the term by
                // ~1.5-4 % on the lattice at h/dx = 1.3-1.5).
                let visc = ph.m * ph.nu * (ri + rj) / (ri * rj) * f;
                let vwj = if wall { velw(j) } else { vj };
                for k in 0..D {
                    a[k] += press * dx[k] + visc * (vi[k] - vwj[k]);
                }
            }
            *dr = d + ph.delta * h * ph.c0 * diff;
            *acc = a;
            a.iter().map(|x| x * x).sum::<f64>()
        })
        .reduce(|| 0.0, f64::max)
        .sqrt()
}

/// Particle shifting displacements `dr` (zero for walls and near the free
/// surface) and the first-order corrections of the carried velocity `dv`
/// and density `drho` (`(dr . grad) v`, `dr . grad rho`); `dt` is the step
/// just taken and `dx` the particle spacing. The state's `vel` and `rho`
/// must be the current ones (walls: `vw` for the velocity gradient, their
/// extrapolated density).
#[allow(clippy::too_many_arguments)]
pub fn shifting<const D: usize>(
    s: &State<D>,
    ph: &Physics<D>,
    coeff: f64,
    dt: f64,
    dx_lattice: f64,
    dr: &mut [[f64; D]],
    dv: &mut [[f64; D]],
    drho: &mut [f64],
) {
    let args = (coeff, dt, dx_lattice);
    with_shape!(s.kernel.kind(), S => shifting_with::<S, D>(s, ph, args, dr, dv, drho))
}

/// [`shifting`] for the kernel shape `S` (the kernel inlined into the
/// loop).
fn shifting_with<S: KernelShape, const D: usize>(
    s: &State<D>,
    ph: &Physics<D>,
    (coeff, dt, dx_lattice): (f64, f64, f64),
    dr: &mut [[f64; D]],
    dv: &mut [[f64; D]],
    drho: &mut [f64],
) {
    let h = s.kernel.h();
    let w_dx = s.kernel.w(dx_lattice);
    let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| s.pos[a][i]) };
    let rr = s.kernel.radius() * s.kernel.radius();
    let limit = 0.1 * dx_lattice;
    dr.par_iter_mut()
        .zip(dv.par_iter_mut())
        .zip(drho.par_iter_mut())
        .enumerate()
        .for_each(|(i, ((out, dvi), dri))| {
            *out = [0.0; D];
            *dvi = [0.0; D];
            *dri = 0.0;
            if s.kind[i] != 0 {
                return;
            }
            let xi = point(i);
            let speed = (0..D)
                .map(|k| s.vel[k][i] * s.vel[k][i])
                .sum::<f64>()
                .sqrt();
            let mut grad = [0.0; D];
            let mut grad_rho = [0.0; D];
            let mut grad_v = [[0.0; D]; D];
            let mut divr = 0.0;
            for &j in s.nl.of(i) {
                let j = j as usize;
                let d = s.cells.delta(&xi, &point(j));
                let r2: f64 = d.iter().map(|x| x * x).sum();
                // The lists' skin: such a pair adds nothing.
                if r2 >= rr {
                    continue;
                }
                let (w, f) = s.kernel.w_and_grad_of::<S>(r2);
                let vj = ph.m / s.rho[j];
                let q = w / w_dx;
                let corr = 1.0 + 0.2 * q * q * q * q;
                let wall = s.kind[j] != 0;
                let drho_ij = s.rho[j] - s.rho[i];
                for k in 0..D {
                    grad[k] += vj * corr * f * d[k];
                    grad_rho[k] += vj * drho_ij * f * d[k];
                }
                for (a, ga) in grad_v.iter_mut().enumerate() {
                    let va = if wall { s.vw[a][j] } else { s.vel[a][j] };
                    let dva = vj * (va - s.vel[a][i]) * f;
                    for k in 0..D {
                        ga[k] += dva * d[k];
                    }
                }
                divr -= vj * f * r2;
            }
            if divr < 0.85 * D as f64 {
                return;
            }
            let scale = coeff * h * speed * dt;
            let mut v: [f64; D] = std::array::from_fn(|k| -scale * grad[k]);
            let len = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            if len > limit {
                for x in &mut v {
                    *x *= limit / len;
                }
            }
            *dri = (0..D).map(|k| v[k] * grad_rho[k]).sum::<f64>();
            *dvi = std::array::from_fn(|a| (0..D).map(|k| v[k] * grad_v[a][k]).sum::<f64>());
            *out = v;
        });
}
