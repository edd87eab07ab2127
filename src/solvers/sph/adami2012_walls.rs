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
use crate::core::sph_kernels::FixedKernel;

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

/// Writes the wall particles' pressure `p_w` and density `rho_w` (fluid
/// entries: copies of the inputs) and the no-slip velocity `vw` (fluid
/// entries: their velocity); `rho_of_p` inverts the equation of state.
pub fn extrapolate<const D: usize>(
    inp: &WallInputs<D>,
    p_w: &mut [f64],
    rho_w: &mut [f64],
    vw: &mut [Vec<f64>; D],
    rho_of_p: impl Fn(f64) -> f64 + Sync,
) {
    let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| inp.pos[a][i]) };
    // Pressures and densities.
    p_w.par_iter_mut()
        .zip(rho_w.par_iter_mut())
        .enumerate()
        .for_each(|(i, (p, rw))| {
            if inp.kind[i] == 0 {
                (*p, *rw) = (inp.p[i], inp.rho[i]);
                return;
            }
            let xi = point(i);
            let (mut sw, mut sp) = (0.0, 0.0);
            for &j in inp.nl.of(i) {
                let j = j as usize;
                if inp.kind[j] != 0 {
                    continue;
                }
                let d = inp.cells.delta(&xi, &point(j));
                let r = d.iter().map(|x| x * x).sum::<f64>().sqrt();
                let w = inp.kernel.w(r);
                let gd: f64 = (0..D).map(|a| inp.g[a] * d[a]).sum();
                sw += w;
                sp += w * (inp.p[j] + inp.rho[j] * gd);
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
        });
    no_slip_velocity(inp, vw);
}

/// Writes the no-slip velocity `vw` of the wall particles (fluid entries:
/// their velocity). One sweep over the wall particles' neighbour lists per
/// axis.
pub fn no_slip_velocity<const D: usize>(inp: &WallInputs<D>, vw: &mut [Vec<f64>; D]) {
    let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| inp.pos[a][i]) };
    for (a, vwa) in vw.iter_mut().enumerate() {
        vwa.par_iter_mut().enumerate().for_each(|(i, v)| {
            if inp.kind[i] == 0 {
                *v = inp.vel[a][i];
                return;
            }
            let xi = point(i);
            let (mut sw, mut sv) = (0.0, 0.0);
            for &j in inp.nl.of(i) {
                let j = j as usize;
                if inp.kind[j] != 0 {
                    continue;
                }
                let d = inp.cells.delta(&xi, &point(j));
                let r = d.iter().map(|x| x * x).sum::<f64>().sqrt();
                let w = inp.kernel.w(r);
                sw += w;
                sv += w * inp.vel[a][j];
            }
            *v = 2.0 * inp.vel[a][i] - if sw > 0.0 { sv / sw } else { 0.0 };
        });
    }
}
