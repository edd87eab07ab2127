//! The generalised wall boundary condition of Adami, Hu & Adams (2012), "A
//! generalized wall boundary condition for smoothed particle
//! hydrodynamics", J. Comput. Phys. 231:7057.
//!
//! Every wall (dummy) particle `w` takes the pressure extrapolated from the
//! fluid particles `f` around it, including the hydrostatic part,
//!
//! ```text
//! p_w = ( sum_f p_f W_wf + (g - a_w) . sum_f rho_f (x_w - x_f) W_wf ) / sum_f W_wf
//! ```
//!
//! its density from the equation of state, and, for the viscous term, the
//! no-slip velocity `v_w = 2 v_wall - sum_f v_f W_wf / sum_f W_wf`.
//!
//! Cost: one sweep over the wall particles' neighbour lists.
use rayon::prelude::*;

use crate::core::neighbours::{CellList, NeighbourList};
use crate::core::parallel::DisjointWrites;
use crate::core::sph_kernels::{with_shape, FixedKernel, KernelShape};

/// Inputs of the wall extrapolation.
pub struct WallInputs<'a, const D: usize> {
    /// Positions.
    pub pos: &'a [Vec<f64>; D],
    /// Velocities (walls: their prescribed velocity).
    pub vel: &'a [Vec<f64>; D],
    /// Densities.
    pub rho: &'a [f64],
    /// Pressures (fluid entries are read).
    pub p: &'a [f64],
    /// 1 for walls, 0 for fluid.
    pub kind: &'a [u32],
    /// Neighbour lists.
    pub nl: &'a NeighbourList,
    /// The cell list (for minimum-image distances).
    pub cells: &'a CellList<D>,
    /// Kernel.
    pub kernel: FixedKernel,
    /// Body acceleration (gravity and forcing); walls are at rest.
    pub g: [f64; D],
}

/// Writes the wall particles' pressure `p_w`, density `rho_w` and no-slip
/// velocity `vw` (fluid entries: copies of their pressure, density and
/// velocity); `rho_of_p` inverts the equation of state. One parallel sweep
/// over the wall particles' neighbour lists (a kernel value per pair, the
/// pressure and the `D` velocity sums together; bit for bit the values of
/// one sweep for the pressure and one per axis for the velocity, which
/// on the 3D dam break at 1e4 fluid particles took 12.7 % of a `wcsph`
/// step where this one takes 8.5 %: 5 % more particle-steps per second).
pub fn extrapolate<const D: usize>(
    inp: &WallInputs<D>,
    p_w: &mut [f64],
    rho_w: &mut [f64],
    vw: &mut [Vec<f64>; D],
    rho_of_p: impl Fn(f64) -> f64 + Sync,
) {
    with_shape!(inp.kernel.kind(), S => extrapolate_with::<S, D>(inp, p_w, rho_w, vw, rho_of_p))
}

/// [`extrapolate`] for the kernel shape `S` (the kernel inlined into the
/// loop).
fn extrapolate_with<S: KernelShape, const D: usize>(
    inp: &WallInputs<D>,
    p_w: &mut [f64],
    rho_w: &mut [f64],
    vw: &mut [Vec<f64>; D],
    rho_of_p: impl Fn(f64) -> f64 + Sync,
) {
    let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| inp.pos[a][i]) };
    let rr = inp.kernel.radius() * inp.kernel.radius();
    let out: [DisjointWrites<f64>; D] = vw.each_mut().map(|v| DisjointWrites::new(v));
    p_w.par_iter_mut()
        .zip(rho_w.par_iter_mut())
        .enumerate()
        .for_each(|(i, (p, rw))| {
            if inp.kind[i] == 0 {
                (*p, *rw) = (inp.p[i], inp.rho[i]);
                for (a, o) in out.iter().enumerate() {
                    // SAFETY: entry i of each axis is written by this task only.
                    unsafe { o.write(i, inp.vel[a][i]) };
                }
                return;
            }
            let xi = point(i);
            let (mut sw, mut sp, mut sv) = (0.0, 0.0, [0.0; D]);
            for &j in inp.nl.of(i) {
                let j = j as usize;
                if inp.kind[j] != 0 {
                    continue;
                }
                let d = inp.cells.delta(&xi, &point(j));
                let r2: f64 = d.iter().map(|x| x * x).sum();
                // The lists' skin: such a pair adds nothing.
                if r2 >= rr {
                    continue;
                }
                let (w, _) = inp.kernel.w_and_grad_of::<S>(r2);
                let gd: f64 = (0..D).map(|a| inp.g[a] * d[a]).sum();
                sw += w;
                sp += w * (inp.p[j] + inp.rho[j] * gd);
                for (a, v) in sv.iter_mut().enumerate() {
                    *v += w * inp.vel[a][j];
                }
            }
            // Not clamped at 0: under a free surface a negative pressure
            // marks a dry wall (above the hydrostatic extension of the
            // surface), which the wcsph rates leave out. Clamped and kept,
            // the side walls above a tank's surface pushed its top corner
            // particles off (0.5 m/s^2 at H/dx = 20) and set the tank
            // sloshing: 8.9e-3 sqrt(g H) at t = 0.25; kept with their
            // suction, 3.3e-3 at t = 2 (a pair of cells along the side
            // walls); left out, 0.35e-3.
            *p = if sw > 0.0 { sp / sw } else { 0.0 };
            *rw = rho_of_p(*p);
            for (a, o) in out.iter().enumerate() {
                let mean = if sw > 0.0 { sv[a] / sw } else { 0.0 };
                // SAFETY: entry i of each axis is written by this task only.
                unsafe { o.write(i, 2.0 * inp.vel[a][i] - mean) };
            }
        });
}
