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
//! and the pressure of both is `p = rho (k + kv)`, reported filtered
//! ([`reported_pressure`]) and times the lattice's gradient moment
//! ([`super::lattice::lattice_gradient_moment`]). The iterations
//! (`Settings::iteration`) are by default Chebyshev-accelerated Jacobi
//! ([`Iteration::Chebyshev`]): each update is a weighted sum of the Jacobi
//! increment above and the previous update, the weights those of the
//! Chebyshev polynomials on the spectral interval [`spectral_bounds`]
//! (0.1 to 1.5 times the spectral radius of the operator on the kernel's
//! lattice, [`lattice_spectral_radius`]: 0.1 to 5.0 in 2D at h/dx = 1.5,
//! 0.1 to 6.3 in 3D at 1.3, wider for wider supports). The operator over
//! its Jacobi diagonal has eigenvalues up to about 4 in 2D and 5 in 3D at
//! the default ratios, so plain Jacobi diverges and needs the relaxation
//! [`relaxation`] (`2 / hi`: 0.40 in 2D, 0.32 in 3D;
//! [`Iteration::Jacobi`]), which leaves the smooth modes to converge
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
//! below `density_tolerance` (relative to `rho0`, at least two
//! iterations), the divergence solve when the mean `(Drho/Dt) / rho0`
//! over the fluid is below `divergence_tolerance`, a rate in 1/s, or by
//! default below 0.1 % of density per step, `0.001 / dt` (Bender &
//! Koschier's and SPlisHSPlasH's per-step tolerance; at least one
//! iteration); both stop at their caps. What the means count is
//! [`Residual`]: under a free surface only compression by default, as
//! Bender & Koschier and SPlisHSPlasH count it, or `|e|` of every particle
//! the solve pushes (the tank at rest needs that). Without a free surface
//! `|e|` everywhere.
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
//! ([`wall_velocity`], as [`super::adami2012_walls::extrapolate`]).
//!
//! Free surface: a particle there has a summation density short of
//! `rho0`; [`SurfaceDensity`] chooses whether it keeps that
//! (Bender & Koschier) or at least the density continuity carries from the
//! last solve (which holds a fluid at rest on its lattice); with the
//! latter the dry walls above the surface ([`dry_walls`]) are left out of
//! every sum, as in [`super::wcsph`] but only farther than
//! [`DRY_WALL_DISTANCE`] from the fluid.
//!
//! Layout: the fluid is the first `n_fluid` particles, cell-sorted every
//! step; the walls follow, static, cell-sorted once. Only the fluid has
//! rows of pairs ([`Pairs`]), each fluid pair stored once (in the row of
//! its lower index: every sweep over the fluid's pairs is a half sweep,
//! [`scatter_sweep`]); the walls' rows are the transposed
//! fluid-wall pairs of the active walls (those with fluid neighbours), so
//! a wall away from the fluid costs nothing per step or iteration.
//!
//! Cost per solver iteration: the update of `k` (O(fluid)), one sweep
//! over the active walls' pairs (their pressure, about 8 flops per pair),
//! and two half sweeps over the fluid's pairs ([`scatter_sweep`]: each
//! pair visited once and added to both rows, Newton's third law), each
//! followed by a pass over the fluid: the velocity update (about 12 flops
//! per pair, the walls' pairs from the fluid's rows, written into a second
//! velocity buffer) and the density rate with the residual and its mean
//! (about 12, over the fluid pairs only: the walls are at rest, and their
//! share is `v_i` times a sum kept per step), both reading the stored
//! gradient factors of [`Pairs`] (8 bytes per pair: index and factor) and
//! gathering the neighbours' positions and `k / rho` or velocities (local
//! after the cell sort). The half sweeps made a step 8 % (SPlisHSPlasH's
//! support) and 11 % (the default) faster on the 3D dam break at 1e4 (2
//! threads, medians of eight and six alternating runs) than the full rows
//! visited from both ends. Per step: the fluid's cell sort and one pass over
//! the candidates (of the fluid, those above the row) that stores the
//! pairs' kernel values and gradient factors (one square root and one
//! kernel evaluation per stored pair), the
//! walls' transposition, one sweep for `rho` and `alpha` and one for the
//! non-pressure forces.
//! Nothing is allocated: every buffer lives in [`Buffers`] and [`Pairs`].
use rayon::prelude::*;

use crate::core::isa::{run_with, unfused_isa, Isa, IsaKernel};
use crate::core::neighbours::CellList;
use crate::core::parallel::{light_chunks_min_len, DisjointWrites, LIGHT_PASS_MIN_LEN};
use crate::core::sph_kernels::FixedKernel;

use super::lattice::{digits, for_lattice_neighbours};

/// Safety factor of [`spectral_bounds`] over the lattice's spectral
/// radius [`lattice_spectral_radius`]: the disorder of a flowing fluid,
/// the walls and the free surface widen the spectrum past the lattice's.
/// Measured with Wendland C2: 2D at h/dx = 1.5 (lattice radius 3.34)
/// diverged at `hi` = 3 and 3.5 and converged at 4 and 5; 3D at 1.3
/// (4.20) diverged at 4 and converged at 5 and 6. With fixed bounds (5 in
/// 2D, 6 in 3D) the 2D tank diverged in its first step at h/dx = 2.0
/// (radius 5.67) and 2.5 (8.78); it converges at 1.5 times the radius.
pub const SPECTRAL_MARGIN: f64 = 1.5;

/// Chebyshev interval `(lo, hi)` of the spectrum of `A / diag(A)` (the
/// operator from `k` to the density change, over its Jacobi diagonal
/// `1 / (rho_i alpha_i)`), on which [`Iteration::Chebyshev`] tunes its
/// weights, for `kernel` at the lattice spacing `dx`. A mode converges
/// while its eigenvalue is inside `(0, hi + lo)`, so `hi` bounds the
/// spectrum: [`SPECTRAL_MARGIN`] times [`lattice_spectral_radius`] (5.0 in
/// 2D at h/dx = 1.5, 6.3 in 3D at 1.3 with Wendland C2). `lo` is the
/// smallest eigenvalue the warm-started residual excites much: in 3D at
/// `hi` = 6 the dam break at 1e4 particles took 5.1 density iterations
/// per step at `lo` = 0.1, 5.9 at 0.2 and 7.3 at 0.3 (5e4: 7.5, 12.1,
/// 11.6); in 2D at `hi` = 5 the tank took 7.0 at 0.1 and 8.0 at 0.2.
pub fn spectral_bounds<const D: usize>(kernel: &FixedKernel, dx: f64) -> (f64, f64) {
    (
        0.1,
        SPECTRAL_MARGIN * lattice_spectral_radius::<D>(kernel, dx),
    )
}

/// Jacobi relaxation for the spectral bound `hi` of [`spectral_bounds`]:
/// `2 / hi`, so that every mode below `hi` converges (0.40 in 2D at h/dx
/// = 1.5, 0.32 in 3D at 1.3). `alpha_i` is the diagonal of the
/// double-summation pressure operator, whose spectrum relative to it
/// reaches 2 already for the `(-1/4, 0, 1/2, 0, -1/4)` stencil of the 1D
/// analogue and exceeds it on particles: unrelaxed (the papers' 1) and at
/// 0.8 the 2D hydrostatic tank diverged once a solve ran past a few
/// iterations, 0.5 converged; the 3D dam break diverged at 0.5 and
/// converged at 0.35 and 0.25.
pub fn relaxation(hi: f64) -> f64 {
    2.0 / hi
}

/// The divergence solve's default tolerance: the mean relative density
/// change over one step, `dt (Drho/Dt) / rho0`, that it iterates down to
/// (0.1 %, Bender & Koschier's and SPlisHSPlasH's `maxErrorV`). A fixed
/// rate of 0.1/s (0.05-0.07 % per step on the 3D dam break) gave the same
/// fronts (2D dam break at a/16 6.9 % off Martin & Moyce at 0.05, 0.1,
/// 0.2 and 0.4/s) for more iterations: 2.4 + 5.0 per step against 3.5 +
/// 1.8 on the 3D dam break at 1e5 fluid particles, the first 20 steps.
pub const DIVERGENCE_PER_STEP: f64 = 1e-3;

/// Settings of the two solves (`[method]` keys of `dfsph`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Mean relative density error the density solve iterates down to.
    pub density_tolerance: f64,
    /// Mean relative density change rate (1/s) the divergence solve
    /// iterates down to; `None`: [`DIVERGENCE_PER_STEP`] over the step.
    pub divergence_tolerance: Option<f64>,
    /// Iteration cap of the density solve.
    pub max_iterations: usize,
    /// Iteration cap of the divergence solve.
    pub max_divergence_iterations: usize,
    /// The iteration of both solves.
    pub iteration: Iteration,
    /// Chebyshev interval of the operator's spectrum ([`spectral_bounds`]).
    pub spectrum: (f64, f64),
    /// The density of the free surface's particles.
    pub surface: SurfaceDensity,
    /// What the tolerances measure.
    pub residual: Residual,
}

/// What the solves' tolerances measure (`method.residual`): the mean over
/// the fluid of the density solve's `(rho*_i - rho0) / rho0` and of the
/// divergence solve's `(Drho_i/Dt) / rho0`, counted as follows.
///
/// [`Residual::Compression`] counts only compression, `max(e_i, 0)`: the
/// "average density error" of Bender & Koschier and of SPlisHSPlasH, the
/// flows' default under a free surface. [`Residual::Absolute`] counts
/// `|e_i|` of every particle the solve pushes (and of every compressed
/// one): a particle the projected Jacobi iteration has over-expanded
/// counts too. The density tolerance then means more, at a price: on the
/// 3D dam break at 1e4 fluid particles (cubic spline, h/dx = 1.0, the
/// divergence tolerance 0.173/s that SPlisHSPlasH's 0.1 % is at its time
/// step) the solves took 2.3 + 1.7 iterations per step with compression
/// and 5.5 + 1.0 with the absolute residual, for the same front (2D dam
/// break at a/16: 6.9 % and 6.8 % off Martin & Moyce; 3D at a/8: 1.284 at
/// t = 0.2 either way). The tank at rest needs the absolute residual
/// (its default): with compression its pressure was 18.8 % off the
/// hydrostatic one (2D, H/dx = 20, tolerance 1e-5), the particles short
/// of density that the solve pushes too hard going uncounted. Without a
/// free surface `k` has both signs and the residual is absolute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Residual {
    /// `max(e_i, 0)`.
    #[default]
    Compression,
    /// `|e_i|` where `k_i > 0` or `e_i > 0`.
    Absolute,
}

impl Residual {
    /// Names in the scene file, in the order of the variants.
    pub const NAMES: &'static [&'static str] = &["compression", "absolute"];

    /// The variant named `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "compression" => Some(Residual::Compression),
            "absolute" => Some(Residual::Absolute),
            _ => None,
        }
    }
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

/// The density a particle at the free surface (`h |sum_j V_j grad W_ij|`
/// above [`SURFACE_GRADIENT`]) takes in the solves (`method.surface_density`).
///
/// A summation density is short of `rho0` at a free surface by
/// construction: on the square lattice of a tank at rest the top row
/// holds 75 % of a full kernel sum and the next one 98 %. With
/// [`SurfaceDensity::Summation`] (Bender & Koschier's) those rows get no
/// pressure from the projected solve and fall into the rows below until
/// their sums reach `rho0`: by t = 2 the top two rows of the 2D tank have
/// merged into one of twice the density, and the column rearranges in
/// bursts (1-3e-2 sqrt(g H) over t = 0.25-4 at H/dx = 20).
/// [`SurfaceDensity::Continuity`] gives such a particle the larger of its
/// summation density and the density that continuity carries from the
/// last step's density solve, `rho_i + dt Drho_i/Dt` (which that solve
/// drove to `rho0` where it pushed, and below where the particle was let
/// expand): a particle that is not separating keeps `rho0` and so its
/// pressure, one that separates falls back to its summation density. The
/// interior keeps the summation density (the continuity one would drift).
/// With the continuity density the dry walls ([`dry_walls`]) leave the
/// sums: held surface particles then see nothing above the surface at a
/// side wall either. Under the summation density they stay: leaving them
/// out changed neither the tank (1-3.9e-2 sqrt(g H) either way) nor the
/// 2D dam break's front (6.8 % off Martin & Moyce), and it cost the 3D dam
/// break at 1e4 particles 4-9 % of its throughput (2.5 to 3.4 divergence
/// iterations per step over its first 40).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SurfaceDensity {
    /// The summation density everywhere.
    #[default]
    Summation,
    /// At the free surface the larger of the summation density and the
    /// continuity density of the last step's solve.
    Continuity,
}

impl SurfaceDensity {
    /// Names in the scene file, in the order of the variants.
    pub const NAMES: &'static [&'static str] = &["summation", "continuity"];

    /// The variant named `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "summation" => Some(SurfaceDensity::Summation),
            "continuity" => Some(SurfaceDensity::Continuity),
            _ => None,
        }
    }
}

/// Free-surface flag of [`SurfaceDensity::Continuity`]: `h |sum_j V_j
/// grad W_ij|` (fluid and walls) above this, 0 inside a full support. On
/// the 2D tank at h/dx = 1.39 the thresholds 0.02 and 0.05 flagged the same
/// particles (the same run to the digit); at 0.1 the top rows were no
/// longer all held and the tank moved at 2.3e-2 sqrt(g H) at t = 0.5.
pub const SURFACE_GRADIENT: f64 = 0.05;

/// A wall particle counts as dry ([`dry_walls`]) only farther than this
/// many lattice spacings from every fluid particle: the wall next to a
/// fluid particle (one spacing away across the wall's face) stays, so that
/// a particle at the top of a side wall or falling along it keeps the
/// wall's push. Without this distance, particles of the 2D dam break's
/// collapsing column crossed the left wall at t = 0.45 (0.5 dx into it).
pub const DRY_WALL_DISTANCE: f64 = 1.2;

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
    /// The density of the particles at the free surface.
    pub surface: SurfaceDensity,
    /// What the solves' tolerances measure (absolute without a free
    /// surface).
    pub residual: Residual,
    /// Fewest neighbours (self included) of a particle in the divergence
    /// solve.
    pub min_neighbours: usize,
    /// Number of fluid particles (the means of the residuals).
    pub n_fluid: usize,
}

impl<const D: usize> Physics<D> {
    /// Whether any viscosity acts (laminar or artificial): otherwise the
    /// non-pressure acceleration is the body force alone, without a sweep
    /// over the pairs ([`non_pressure`]) or the walls' no-slip velocities.
    pub fn viscous(&self) -> bool {
        self.nu > 0.0 || self.alpha * self.c_av > 0.0
    }

    /// Whether the free surface's particles take the continuity density
    /// ([`SurfaceDensity::Continuity`]; then the dry walls leave the sums).
    pub fn holds_surface(&self) -> bool {
        self.free_surface && self.surface == SurfaceDensity::Continuity
    }
}

/// The pairs inside the kernel support with their kernel values, built
/// once per step straight from the cell lists ([`Pairs::build`]) and read
/// by every sweep of the step (densities, both solves' iterations,
/// forces): the square root and the kernel polynomial are evaluated once
/// per pair and step instead of once per pair and sweep. `W` and `F` are
/// kept in single precision (rounded once from the double-precision
/// kernel, 2^-24 relative; the sums stay in double): the tests' results
/// barely moved (3D dam break front 1.284 at t = 0.2 and 2D front 6.8 %
/// off, as before; 2D tank 66.5 density iterations per step against
/// 66.6), and on the 3D dam break the medians of five alternating runs
/// were 7 %, 3.5 % and 0.2 % faster at 1e4, 5e4 and 1e5 fluid particles.
/// The gradient `grad W_ij` is stored too, in single precision (rounded
/// once from `F_ij (x_i - x_j)` in double): the pressure update, the
/// density rate and the densities read it (16 bytes per pair in 3D)
/// instead of gathering `x_j` and subtracting. Their sweeps took 11-12 %
/// less time and the build about 22 % more (the 12 more bytes a pair it
/// writes), 4 % (like-for-like scene, five alternating runs) and 7 %
/// (default, three) less per step at 1e4 fluid particles on 2 threads.
/// (In double precision, before the half sweeps, stored gradient vectors
/// were slower than the gathers.) 24 bytes per pair in 3D, 20 in 2D.
///
/// Layout: the fluid is the first `n_fluid` particles, cell-sorted every
/// step; the walls follow, cell-sorted once (they are static). Only the
/// fluid has rows: its fluid neighbours above it (each fluid pair once, in
/// the row of its lower index, for the half sweeps of [`scatter_sweep`];
/// in increasing index) and all its wall neighbours, compressed, with the
/// offset where each row's wall pairs begin, stored by chunks
/// of [`ROW_CHUNK`] consecutive rows, each chunk's entries contiguous and
/// written by the task that finds them (no copy into one array). The
/// walls' rows (their fluid neighbours, which the wall pressure and the
/// no-slip velocity read) are the transposed fluid-wall pairs, kept only
/// for the active walls (those with fluid neighbours), in increasing fluid
/// index: a wall without fluid neighbours costs nothing per sweep.
#[derive(Debug, Default)]
pub struct Pairs {
    /// Number of rows (the fluid).
    rows: usize,
    /// Dimensions of the gradients.
    dim: usize,
    /// Whether the cells have a periodic axis (minimum-image distances).
    periodic: bool,
    /// The rows, [`ROW_CHUNK`] per chunk (kept between steps).
    chunks: Vec<RowChunk>,
    /// Number of pairs.
    total: usize,
    /// The active walls (particle indices, increasing).
    active: Vec<u32>,
    /// Their rows: fluid index and `W` of each pair.
    wall_start: Vec<u32>,
    wall_j: Vec<u32>,
    wall_w: Vec<f32>,
    /// Transposition scratch: per (row chunk, wall) the counts.
    counts: Vec<u32>,
}

/// [`ROW_CHUNK`] consecutive rows of [`Pairs`] and the scratch of the task
/// that builds them.
#[derive(Debug, Default)]
struct RowChunk {
    /// Offsets of the rows in `j`, `w`, `f` (one more than the rows).
    start: Vec<u32>,
    /// Per row, the offset where its wall pairs begin (its fluid pairs
    /// come first, in increasing index).
    fluid_end: Vec<u32>,
    /// The largest fluid neighbour index of the chunk's rows (0 if none).
    max_fluid: u32,
    /// Neighbour index, `W_ij` and `F_ij` of each pair.
    j: Vec<u32>,
    w: Vec<f32>,
    f: Vec<f32>,
    /// `grad W_ij = F_ij (x_i - x_j)` of each pair, per axis (the first
    /// `D`).
    g: [Vec<f32>; 3],
    /// The candidate runs of the current cell.
    runs: Vec<(u32, u32)>,
    /// The current cell's candidates, gathered from its runs: index and
    /// position (the first `D` axes), contiguous.
    cand_j: Vec<u32>,
    cand_x: [Vec<f64>; 3],
    /// The current row's squared distances to the candidates.
    r2: Vec<f64>,
    /// The current row's candidates inside the support (index, squared
    /// distance).
    kept_j: Vec<u32>,
    kept_r: Vec<f64>,
    /// Their offsets `x_i - x_j` (the first `D` axes).
    kept_d: [Vec<f64>; 3],
}

impl RowChunk {
    /// Neighbour indices, `W` and `F` of row `o`'s fluid pairs (`j > i`).
    #[cfg(test)]
    fn upper_row(&self, o: usize) -> (&[u32], &[f32], &[f32]) {
        let (lo, hi) = (self.start[o] as usize, self.fluid_end[o] as usize);
        (&self.j[lo..hi], &self.w[lo..hi], &self.f[lo..hi])
    }

    /// Neighbour indices, `W` and `F` of row `o`'s wall pairs.
    #[inline]
    fn wall_pairs(&self, o: usize) -> (&[u32], &[f32], &[f32]) {
        let (lo, hi) = (self.fluid_end[o] as usize, self.start[o + 1] as usize);
        (&self.j[lo..hi], &self.w[lo..hi], &self.f[lo..hi])
    }

    /// The pairs `lo..hi` of the chunk, each with its stored `grad W`:
    /// `f(j, W, F, grad W)`.
    #[inline(always)]
    fn for_pairs<const D: usize>(
        &self,
        (lo, hi): (usize, usize),
        mut f: impl FnMut(usize, f64, f64, [f64; D]),
    ) {
        let (js, ws, fs) = (&self.j[lo..hi], &self.w[lo..hi], &self.f[lo..hi]);
        let gs: [&[f32]; D] = std::array::from_fn(|a| &self.g[a][lo..hi]);
        for (t, ((&j, &w), &fv)) in js.iter().zip(ws).zip(fs).enumerate() {
            // SAFETY: every axis's gradients span the chunk's pairs
            // (written with them by the build), so `t` is in bounds.
            let g = std::array::from_fn(|a| unsafe { *gs[a].get_unchecked(t) } as f64);
            f(j as usize, w as f64, fv as f64, g);
        }
    }

    /// The range of row `o`'s fluid pairs (`j > i`) in the chunk.
    #[inline(always)]
    fn upper_range(&self, o: usize) -> (usize, usize) {
        (self.start[o] as usize, self.fluid_end[o] as usize)
    }

    /// The range of row `o`'s wall pairs in the chunk.
    #[inline(always)]
    fn wall_range(&self, o: usize) -> (usize, usize) {
        (self.fluid_end[o] as usize, self.start[o + 1] as usize)
    }
}

/// Rows per task of [`Pairs::build`]: fixed, so that the pairs do not
/// depend on the number of threads.
const ROW_CHUNK: usize = 256;

/// Row chunks of the wall transposition (fixed: deterministic order).
const WALL_CHUNKS: usize = 2;

/// Particles per partial sum of the residual means: fixed blocks summed in
/// order, so that the means do not depend on the number of threads.
const SUM_BLOCK: usize = 512;

impl Pairs {
    /// Builds the fluid's rows: the fluid particles `0..n_fluid` of `pos`
    /// are cell-sorted in `fluid` (adopted order), the walls
    /// `n_fluid..` in `walls` (same grid, adopted order, indices relative
    /// to `n_fluid`). Keeps the candidates with `r_ij` inside the support
    /// of `kernel` and stores `W_ij`, the gradient factor `F_ij` and the
    /// gradient `grad W_ij = F_ij (x_i - x_j)`; then transposes the fluid-wall
    /// pairs into the active walls' rows. Per cell (cells as wide as the
    /// support, reach 1), its candidates are gathered once into
    /// contiguous arrays, trimmed to those within the support of the box
    /// of the cell's particles ([`gather_near_box`]: about 3 candidates
    /// per pair in 3D); per row and block of 64 candidates, one pass of
    /// squared distances (5 flops each) that sets a bit per candidate
    /// inside the support, then a loop over the set bits keeps them (one
    /// branch per kept pair, none per candidate), then one vectorised
    /// kernel loop ([`FixedKernel::w_and_gradient`]: a square root and
    /// a division per pair) into the task's own chunk of rows (24 bytes
    /// per pair in 3D), and a counting sort of the fluid-wall pairs (O(pairs +
    /// walls)). No allocation once sized. On the 3D dam break at 1e4
    /// fluid particles (2 threads, one run) this build took 2.1 ms for
    /// 2.9e5 pairs (cubic spline, h/dx = 1.0), against 2.3 ms with the
    /// distances in a pass of their own and every candidate stored and
    /// counted without a branch. The rows' pass is compiled for AVX2
    /// where the CPU has it ([`unfused_isa`]; the same pairs bit for bit):
    /// 4.0 ms instead of 4.8-5.1 for that build on one thread.
    pub fn build<const D: usize>(
        &mut self,
        pos: &[Vec<f64>; D],
        n_fluid: usize,
        fluid: &CellList<D>,
        walls: &CellList<D>,
        kernel: FixedKernel,
    ) {
        self.build_with(unfused_isa(), pos, n_fluid, fluid, walls, kernel);
    }

    /// [`Pairs::build`] with the rows' pass compiled for `isa` (the same
    /// pairs bit for bit with every instruction set without fused
    /// multiply-adds).
    fn build_with<const D: usize>(
        &mut self,
        isa: Isa,
        pos: &[Vec<f64>; D],
        n_fluid: usize,
        fluid: &CellList<D>,
        walls: &CellList<D>,
        kernel: FixedKernel,
    ) {
        let nf = n_fluid;
        let np = pos[0].len();
        self.rows = nf;
        self.dim = D;
        self.periodic = fluid.any_periodic();
        let n_chunks = nf.div_ceil(ROW_CHUNK);
        if self.chunks.len() < n_chunks {
            self.chunks.resize_with(n_chunks, RowChunk::default);
        }
        let fast = !fluid.any_periodic();
        let input = BuildInput {
            pos,
            nf,
            fluid,
            walls,
            kernel,
            fast,
        };
        self.chunks[..n_chunks]
            .par_iter_mut()
            .enumerate()
            .for_each(|(c, ch)| run_with(isa, BuildRows { c, ch, input }));
        self.total = self.chunks[..n_chunks].iter().map(|c| c.j.len()).sum();
        self.transpose_walls(nf, np - nf);
    }

    /// The active walls' rows from the fluid-wall pairs: a counting sort
    /// by wall in [`WALL_CHUNKS`] row chunks (count, prefix over walls and
    /// chunks, scatter), so each wall's row lists its fluid neighbours in
    /// increasing index. Visits only the rows' wall pairs (from
    /// `fluid_end`): O(wall pairs + WALL_CHUNKS walls).
    fn transpose_walls(&mut self, nf: usize, nw: usize) {
        let chunk = nf.div_ceil(WALL_CHUNKS).max(1);
        self.counts.clear();
        self.counts.resize(WALL_CHUNKS * nw.max(1), 0);
        // Calls `f(i, w, b)` for the pairs of rows `i` of chunk `c` with a
        // wall, `w` the pair's kernel value, `b` the wall's index among
        // the walls.
        fn for_rows(
            (chunks, nf, chunk): (&[RowChunk], usize, usize),
            c: usize,
            mut f: impl FnMut(usize, f32, usize),
        ) {
            for i in (c * chunk).min(nf)..((c + 1) * chunk).min(nf) {
                let (cols, ws, _) = chunks[i / ROW_CHUNK].wall_pairs(i % ROW_CHUNK);
                for (&j, &w) in cols.iter().zip(ws) {
                    f(i, w, j as usize - nf);
                }
            }
        }
        let rows = (&self.chunks[..], nf, chunk);
        let min_len = light_chunks_min_len(nf, WALL_CHUNKS);
        if nw > 0 {
            self.counts
                .par_chunks_mut(nw)
                .enumerate()
                .with_min_len(min_len)
                .for_each(|(c, counts)| for_rows(rows, c, |_, _, b| counts[b] += 1));
        }
        // Prefix in (wall, chunk) order: counts become offsets.
        self.active.clear();
        self.wall_start.clear();
        let mut acc = 0u32;
        for b in 0..nw {
            let before = acc;
            for c in 0..WALL_CHUNKS {
                let v = self.counts[c * nw + b];
                self.counts[c * nw + b] = acc;
                acc += v;
            }
            if acc > before {
                self.active.push((nf + b) as u32);
                self.wall_start.push(before);
            }
        }
        self.wall_start.push(acc);
        self.wall_j.resize(acc as usize, 0);
        self.wall_w.resize(acc as usize, 0.0);
        let (out_j, out_w) = (
            DisjointWrites::new(&mut self.wall_j),
            DisjointWrites::new(&mut self.wall_w),
        );
        if nw > 0 {
            self.counts
                .par_chunks_mut(nw)
                .enumerate()
                .with_min_len(min_len)
                .for_each(|(c, offsets)| {
                    for_rows(rows, c, |i, w, b| {
                        // SAFETY: each (chunk, wall) owns the disjoint
                        // range [offsets[b], offsets[b] + its count).
                        unsafe {
                            out_j.write(offsets[b] as usize, i as u32);
                            out_w.write(offsets[b] as usize, w);
                        }
                        offsets[b] += 1;
                    })
                });
        }
    }

    /// Leaves the walls flagged in `dry` (per particle, walls from `nf`
    /// on) out of every sum: their pairs' `W` and `F` in the fluid's rows
    /// and their own rows' `W` become 0 (the walls stay active: their
    /// extrapolated pressure and velocity are then 0 and unused). One
    /// parallel pass over the fluid's pairs.
    pub fn drop_walls(&mut self, nf: usize, dry: &[bool]) {
        if !dry[nf..].contains(&true) {
            return;
        }
        let n_chunks = self.rows.div_ceil(ROW_CHUNK);
        self.chunks[..n_chunks].par_iter_mut().for_each(|c| {
            for (t, &j) in c.j.iter().enumerate() {
                if j as usize >= nf && dry[j as usize] {
                    c.w[t] = 0.0;
                    c.f[t] = 0.0;
                    for g in c.g.iter_mut().filter(|g| !g.is_empty()) {
                        g[t] = 0.0;
                    }
                }
            }
        });
        for (k, &b) in self.active.iter().enumerate() {
            if dry[b as usize] {
                let (lo, hi) = (self.wall_start[k] as usize, self.wall_start[k + 1] as usize);
                self.wall_w[lo..hi].fill(0.0);
            }
        }
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Bytes of one entry of the fluid's rows in `dim` dimensions (index,
    /// `W`, `F`, `grad W`).
    pub const fn row_bytes(dim: usize) -> u64 {
        (size_of::<u32>() + (2 + dim) * size_of::<f32>()) as u64
    }
    /// Bytes of one entry of the walls' rows (fluid index, `W`).
    pub const WALL_ROW_BYTES: u64 = (size_of::<u32>() + size_of::<f32>()) as u64;

    /// Bytes held by the rows of the pairs and of the active walls.
    pub fn held_bytes(&self) -> u64 {
        Self::row_bytes(self.dim) * self.total as u64
            + Self::WALL_ROW_BYTES * self.wall_j.len() as u64
    }

    /// Number of active walls (with fluid neighbours).
    pub fn n_active_walls(&self) -> usize {
        self.active.len()
    }
}

/// One chunk of [`Pairs::build`]'s rows, as an [`IsaKernel`] (compiled
/// for the unfused vector instruction set, [`unfused_isa`]).
struct BuildRows<'a, const D: usize> {
    /// The chunk's index and rows.
    c: usize,
    ch: &'a mut RowChunk,
    input: BuildInput<'a, D>,
}

/// What every chunk of [`Pairs::build`] reads.
#[derive(Clone, Copy)]
struct BuildInput<'a, const D: usize> {
    pos: &'a [Vec<f64>; D],
    nf: usize,
    fluid: &'a CellList<D>,
    walls: &'a CellList<D>,
    kernel: FixedKernel,
    /// No periodic axis (plain differences).
    fast: bool,
}

impl<const D: usize> IsaKernel for BuildRows<'_, D> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        let BuildRows { c, ch, input } = self;
        let (pos, nf, fluid) = (input.pos, input.nf, input.fluid);
        let (walls, kernel, fast) = (input.walls, input.kernel, input.fast);
        let rr = kernel.radius() * kernel.radius();
        let RowChunk {
            start,
            fluid_end,
            max_fluid,
            j: cols,
            w: ws,
            f: fs,
            g: gs,
            runs,
            cand_j,
            cand_x,
            r2,
            kept_j,
            kept_r,
            kept_d,
        } = ch;
        start.clear();
        start.push(0);
        fluid_end.clear();
        *max_fluid = 0;
        // `W`, `F` and the gradients keep their length from the last build
        // (grown where short, cut at the end): written once, not zeroed
        // first.
        cols.clear();
        let (mut last, mut n) = (usize::MAX, 0);
        for i in c * ROW_CHUNK..((c + 1) * ROW_CHUNK).min(nf) {
            let cell = fluid.sorted_cell(i);
            if cell != last {
                // Consecutive particles mostly share their cell,
                // and then their candidates: gathered once.
                runs.clear();
                fluid.for_each_cell_run(cell, |lo, hi| runs.push((lo as u32, hi as u32)));
                walls.for_each_cell_run(cell, |lo, hi| {
                    runs.push(((nf + lo) as u32, (nf + hi) as u32))
                });
                n = runs.iter().map(|&(lo, hi)| (hi - lo) as usize).sum();
                if cand_j.len() < n {
                    cand_j.resize(n, 0);
                    cand_x[..D].iter_mut().for_each(|x| x.resize(n, 0.0));
                    r2.resize(n, 0.0);
                    kept_j.resize(n, 0);
                    kept_r.resize(n, 0.0);
                    kept_d[..D].iter_mut().for_each(|x| x.resize(n, 0.0));
                }
                n = if fast {
                    gather_near_box(i, cell, (fluid, nf), pos, runs, rr, cand_j, cand_x)
                } else {
                    gather(pos, runs, cand_j, cand_x)
                };
                last = cell;
            }
            let p: [f64; D] = std::array::from_fn(|a| pos[a][i]);
            // A row keeps its fluid neighbours above it: without a
            // periodic axis the candidates are in increasing index (the
            // fluid's, then the walls'), so those up to `i` are skipped.
            let first = if fast {
                cand_j[..n].partition_point(|&j| j as usize <= i)
            } else {
                0
            };
            // Per block of 64 candidates, one pass of squared
            // distances (about 5 flops each) that sets a bit per
            // candidate inside the support, then the set bits
            // are kept (a branch per kept pair, none per
            // candidate).
            let mut k = 0;
            // Plain slices, so the loop keeps their pointers in registers.
            let (kj, kr, cj) = (&mut kept_j[..n], &mut kept_r[..n], &cand_j[..n]);
            let mut kd = kept_d.iter_mut().map(|d| &mut d[..]);
            let kd: [&mut [f64]; D] = std::array::from_fn(|_| kd.next().unwrap());
            let cx: [&[f64]; D] = std::array::from_fn(|a| &cand_x[a][..n]);
            for (c, rs) in r2[first..n].chunks_mut(64).enumerate() {
                let base = first + 64 * c;
                let mut mask = 0u64;
                if fast {
                    let xs: [&[f64]; D] =
                        std::array::from_fn(|a| &cand_x[a][base..base + rs.len()]);
                    for (t, r) in rs.iter_mut().enumerate() {
                        let mut d2 = 0.0;
                        for (&x, &q) in p.iter().zip(&xs) {
                            d2 += (x - q[t]) * (x - q[t]);
                        }
                        *r = d2;
                        mask |= u64::from(d2 < rr) << t;
                    }
                } else {
                    for (t, r) in rs.iter_mut().enumerate() {
                        let q: [f64; D] = std::array::from_fn(|a| cand_x[a][base + t]);
                        *r = fluid.delta(&p, &q).iter().map(|x| x * x).sum();
                        mask |= u64::from(*r < rr) << t;
                    }
                }
                for t in set_bits(mask) {
                    let j = cj[base + t];
                    if j as usize != i {
                        debug_assert!(k < n && kd.iter().all(|d| d.len() >= n));
                        // SAFETY: `k` counts the kept candidates, at most
                        // the row's `n` candidates, and every `kept_*`
                        // holds at least `n` entries (sized with the
                        // candidates).
                        unsafe {
                            *kj.get_unchecked_mut(k) = j;
                            *kr.get_unchecked_mut(k) = rs[t];
                            if fast {
                                for a in 0..D {
                                    *kd[a].get_unchecked_mut(k) = p[a] - cx[a][base + t];
                                }
                            }
                        }
                        k += 1;
                    }
                }
            }
            let at = cols.len();
            // The candidates' runs are the fluid's, then the walls', each
            // in increasing index without a periodic axis (cells in
            // order); a periodic one's wrapped runs are sorted here.
            let fluid = kept_j[..k].partition_point(|&j| (j as usize) < nf);
            if !fast {
                sort_by_index(&mut kept_j[..fluid], &mut kept_r[..fluid]);
                for (t, &j) in kept_j[..k].iter().enumerate() {
                    let q = std::array::from_fn(|a| pos[a][j as usize]);
                    let d = input.fluid.delta(&p, &q);
                    for a in 0..D {
                        kept_d[a][t] = d[a];
                    }
                }
            }
            debug_assert!(kept_j[..fluid].windows(2).all(|w| w[0] < w[1]));
            // Each fluid pair once, in the row of its lower index.
            let below = kept_j[..fluid].partition_point(|&j| (j as usize) < i);
            if fluid > below {
                *max_fluid = (*max_fluid).max(kept_j[fluid - 1]);
            }
            fluid_end.push((at + fluid - below) as u32);
            let kept = below..k;
            cols.extend_from_slice(&kept_j[kept.clone()]);
            let end = cols.len();
            if ws.len() < end {
                for v in [&mut *ws, &mut *fs].into_iter().chain(&mut gs[..D]) {
                    v.resize(end, 0.0);
                }
            }
            let mut gr = gs.iter_mut().map(|g| &mut g[at..end]);
            kernel.w_and_gradient::<D>(
                &kept_r[kept.clone()],
                std::array::from_fn(|a| &kept_d[a][kept.clone()]),
                &mut ws[at..end],
                &mut fs[at..end],
                std::array::from_fn(|_| gr.next().unwrap()),
            );
            start.push(end as u32);
        }
        let end = cols.len();
        for v in [&mut *ws, &mut *fs].into_iter().chain(&mut gs[..D]) {
            v.truncate(end);
        }
    }
}

/// The candidates of `runs` into `cand_j` and `cand_x` (sized for them),
/// contiguous; returns their number. O(candidates).
#[inline(always)]
fn gather<const D: usize>(
    pos: &[Vec<f64>; D],
    runs: &[(u32, u32)],
    cand_j: &mut [u32],
    cand_x: &mut [Vec<f64>; 3],
) -> usize {
    let mut k = 0;
    for &(lo, hi) in runs {
        let (lo, hi) = (lo as usize, hi as usize);
        let to = k..k + (hi - lo);
        for (t, j) in cand_j[to.clone()].iter_mut().zip(lo as u32..) {
            *t = j;
        }
        for a in 0..D {
            cand_x[a][to.clone()].copy_from_slice(&pos[a][lo..hi]);
        }
        k = to.end;
    }
    k
}

/// As [`gather`], keeping only the candidates closer than `sqrt(rr)` to
/// the bounding box of the fluid particles of `cell` (those from `i` on
/// while their cell is `cell`, in `fluid`'s order): no other can be a
/// neighbour of any of them; of the fluid only those above `i` (each row
/// keeps its fluid neighbours above it). With cells as wide as the support this keeps
/// about 0.76 of the 27 cells' candidates in 3D (the box swept by the
/// support's ball), so each of the cell's rows measures fewer distances.
/// Plain differences (no periodic axis). O(candidates): a bit per
/// candidate, a branch per kept one (1.5-2 % of a `dfsph` step faster on
/// the 3D dam break at 1e4 than a branch-free store of every candidate).
// The candidate index reads every axis of `pos` and is stored itself.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
#[inline(always)]
fn gather_near_box<const D: usize>(
    i: usize,
    cell: usize,
    (fluid, nf): (&CellList<D>, usize),
    pos: &[Vec<f64>; D],
    runs: &[(u32, u32)],
    rr: f64,
    cand_j: &mut [u32],
    cand_x: &mut [Vec<f64>; 3],
) -> usize {
    let (mut lo, mut hi) = ([f64::INFINITY; D], [f64::NEG_INFINITY; D]);
    let mut e = i;
    while e < nf && fluid.sorted_cell(e) == cell {
        for a in 0..D {
            lo[a] = lo[a].min(pos[a][e]);
            hi[a] = hi[a].max(pos[a][e]);
        }
        e += 1;
    }
    // Per run and block of 64, a bit per candidate near the box, then the
    // set bits copied (a branch per kept candidate, none per candidate).
    let mut k = 0;
    for &(a0, a1) in runs {
        let (a0, a1) = (a0 as usize, a1 as usize);
        // The rows keep their fluid neighbours above them (from `i + 1`,
        // the cell's first row, on).
        let a0 = if a1 <= nf {
            a0.clamp(i + 1, a1.max(i + 1))
        } else {
            a0
        };
        let mut b0 = a0;
        while b0 < a1 {
            let b1 = (b0 + 64).min(a1);
            let xs: [&[f64]; D] = std::array::from_fn(|a| &pos[a][b0..b1]);
            let mut mask = 0u64;
            for t in 0..b1 - b0 {
                let mut d2 = 0.0;
                for a in 0..D {
                    let q = xs[a][t];
                    let d = (lo[a] - q).max(q - hi[a]).max(0.0);
                    d2 += d * d;
                }
                mask |= u64::from(d2 < rr) << t;
            }
            for t in set_bits(mask) {
                for a in 0..D {
                    cand_x[a][k] = xs[a][t];
                }
                cand_j[k] = (b0 + t) as u32;
                k += 1;
            }
            b0 = b1;
        }
    }
    k
}

/// The indices of the set bits of `mask`, lowest first: the candidates a
/// block's mask keeps, in their order (O(set bits)).
#[inline(always)]
fn set_bits(mut mask: u64) -> impl Iterator<Item = usize> {
    std::iter::from_fn(move || {
        (mask != 0).then(|| {
            let t = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            t
        })
    })
}

/// Sorts `j` increasing, `r` along (insertion sort: a row's wrapped runs
/// are a few sorted pieces; O(n^2) at worst for a row of n).
fn sort_by_index(j: &mut [u32], r: &mut [f64]) {
    for a in 1..j.len() {
        let (ja, ra) = (j[a], r[a]);
        let mut b = a;
        while b > 0 && j[b - 1] > ja {
            j[b] = j[b - 1];
            r[b] = r[b - 1];
            b -= 1;
        }
        j[b] = ja;
        r[b] = ra;
    }
}

/// `v[j]` for a neighbour index `j` of [`Pairs`], without the bounds
/// check in the pair sweeps: the pairs hold particle indices only.
#[inline(always)]
fn at(v: &[f64], j: usize) -> f64 {
    debug_assert!(j < v.len());
    // SAFETY: `j` comes from the rows of `Pairs`, built from candidate
    // ranges of the particle arrays that every swept field spans.
    unsafe { *v.get_unchecked(j) }
}

/// The particles' geometry for one step.
pub struct Geometry<'a, const D: usize> {
    /// Positions.
    pub pos: &'a [Vec<f64>; D],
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

    /// Number of fluid particles (the first ones).
    #[inline]
    fn nf(&self) -> usize {
        self.pairs.rows
    }

    /// The positions as plain slices (held in registers by the sweeps:
    /// their stores cannot alias them).
    #[inline(always)]
    fn slices(&self) -> [&[f64]; D] {
        std::array::from_fn(|a| &self.pos[a][..])
    }

    /// `x_i - x_j` from `xi = x_i` and the positions `xs` (from
    /// [`Self::slices`]; the minimum image where `periodic`): three
    /// subtractions.
    #[inline(always)]
    fn offset(&self, xs: &[&[f64]; D], xi: &[f64; D], j: usize, periodic: bool) -> [f64; D] {
        // Unchecked loads: no panic path, so a sweep whose terms do not
        // read the offset drops it, branch and loads.
        if periodic {
            self.cells.delta(xi, &std::array::from_fn(|a| at(xs[a], j)))
        } else {
            std::array::from_fn(|a| xi[a] - at(xs[a], j))
        }
    }

    /// Calls `f(b, x_i - x_b, W_ib, F_ib, grad W_ib)` for the wall
    /// neighbours `b` of fluid particle `i` (`grad W_ib = F_ib (x_i -
    /// x_b)`, stored), from the stored pairs: three subtractions per pair
    /// (none where `f` reads the stored gradient only).
    #[inline(always)]
    fn for_walls(&self, i: usize, mut f: impl FnMut(usize, [f64; D], f64, f64, [f64; D])) {
        let (xs, xi) = (self.slices(), self.point(i));
        let p = self.pairs;
        let ch = &p.chunks[i / ROW_CHUNK];
        let periodic = p.periodic;
        ch.for_pairs(ch.wall_range(i % ROW_CHUNK), |j, w, fv, grad| {
            f(j, self.offset(&xs, &xi, j, periodic), w, fv, grad);
        });
    }

    /// Calls `f(k, b, row)` in parallel for every active wall `b` (the
    /// `k`-th), `row` its fluid neighbours' indices and kernel values.
    #[inline]
    fn for_active_walls(&self, f: impl Fn(usize, usize, &[u32], &[f32]) + Sync + Send) {
        let p = self.pairs;
        p.active.par_iter().enumerate().for_each(|(k, &b)| {
            let (lo, hi) = (p.wall_start[k] as usize, p.wall_start[k + 1] as usize);
            f(k, b as usize, &p.wall_j[lo..hi], &p.wall_w[lo..hi]);
        });
    }
}

/// Row ranges of the half sweeps ([`scatter_sweep`]): at most this many
/// tasks of whole row chunks, fixed, so that the sums do not depend on the
/// number of threads.
const SCATTER_TASKS: usize = 8;

/// Scratch of the half sweeps ([`scatter_sweep`]).
#[derive(Debug, Default)]
pub struct Scatter {
    /// Per task, the `K` sums (interleaved) of its rows and of the rows
    /// past its end that its upper pairs reach.
    sums: Vec<Vec<f64>>,
    /// Per task: its first row, its end, and how far past its end its
    /// upper pairs reach.
    tasks: Vec<(usize, usize, usize)>,
}

impl Scatter {
    /// The `K` sums of fluid particle `i`, complete: those of its own task
    /// and those of the tasks before it that reach it, in task order.
    /// O(tasks).
    #[inline]
    fn total<const K: usize>(&self, i: usize) -> [f64; K] {
        let mut s = [0.0; K];
        for (sums, &(lo, hi, reach)) in self.sums.iter().zip(&self.tasks) {
            if i < hi + reach {
                for (k, v) in s.iter_mut().enumerate() {
                    *v += sums[(i - lo) * K + k];
                }
            }
            if i < hi {
                break;
            }
        }
        s
    }
}

/// A half sweep over the fluid's pairs (Newton's third law): for every
/// fluid particle `i` the `K` sums `row(i).1 + sum_{j fluid} t(i, j)`
/// into `sc` (read them with [`Scatter::total`]). `row(i)` gives the
/// row's context (passed to `term`, e.g. `v_i`) and its other sums (e.g.
/// over its walls); `term` gets `j`, `x_i - x_j`, `W_ij`, `F_ij` and the
/// stored `grad W_ij` of a pair `i < j` (`x_i - x_j` is not computed
/// where `term` does not read it) and returns `(t(i, j), t(j, i))` (for a pair force `t(j,
/// i) = -t(i, j)`, for a density rate the same). Each fluid pair is
/// stored once, in the row of its lower index ([`RowChunk::upper_range`]),
/// visited once and added to both rows: the
/// rows are cut into at most [`SCATTER_TASKS`] tasks of whole chunks, each
/// adding into a buffer of its own that covers its rows and the rows past
/// its end that its pairs reach (about two layers of cells ahead in the
/// cell order). No locks, no atomics; the sums' order is fixed. Cost per
/// fluid pair: one `term` and `2 K` additions, half the visits of a full
/// sweep.
fn scatter_sweep<const D: usize, const K: usize, R>(
    g: &Geometry<D>,
    sc: &mut Scatter,
    row: impl Fn(usize) -> (R, [f64; K]) + Sync,
    term: impl Fn(&R, usize, [f64; D], f64, f64, [f64; D]) -> ([f64; K], [f64; K]) + Sync,
) {
    let p = g.pairs;
    let nf = p.rows;
    let nc = nf.div_ceil(ROW_CHUNK);
    let per = nc.div_ceil(SCATTER_TASKS).max(1);
    let rows = per * ROW_CHUNK;
    let n_tasks = nf.div_ceil(rows);
    sc.tasks.clear();
    for t in 0..n_tasks {
        let hi = ((t + 1) * rows).min(nf);
        let top = p.chunks[t * per..((t + 1) * per).min(nc)]
            .iter()
            .map(|c| c.max_fluid as usize + 1)
            .max()
            .unwrap_or(0);
        sc.tasks.push((t * rows, hi, top.saturating_sub(hi)));
    }
    if sc.sums.len() < n_tasks {
        sc.sums.resize_with(n_tasks, Vec::new);
    }
    sc.sums.truncate(n_tasks);
    let (xs, periodic) = (g.slices(), p.periodic);
    sc.sums
        .par_iter_mut()
        .zip(sc.tasks.par_iter())
        .for_each(|(sums, &(lo, hi, reach))| {
            sums.clear();
            sums.resize((hi - lo + reach) * K, 0.0);
            let sums = &mut sums[..];
            for i in lo..hi {
                let (ctx, mut a) = row(i);
                let xi: [f64; D] = std::array::from_fn(|k| xs[k][i]);
                let ch = &p.chunks[i / ROW_CHUNK];
                ch.for_pairs(ch.upper_range(i % ROW_CHUNK), |j, w, f, grad| {
                    // Unused by a term that reads the stored gradient
                    // only (the loads then go).
                    let d = g.offset(&xs, &xi, j, periodic);
                    let (ci, cj) = term(&ctx, j, d, w, f, grad);
                    let o = (j - lo) * K;
                    debug_assert!(o + K <= sums.len());
                    for k in 0..K {
                        a[k] += ci[k];
                        // SAFETY: `j < hi + reach` (the reach is the
                        // task's largest neighbour index), so in bounds.
                        unsafe { *sums.get_unchecked_mut(o + k) += cj[k] };
                    }
                });
                for (k, v) in a.iter().enumerate() {
                    sums[(i - lo) * K + k] += v;
                }
            }
        });
}

/// Per-particle buffers of the method, sized once.
#[derive(Debug)]
pub struct Buffers<const D: usize> {
    /// `alpha_i` (0 for walls and isolated particles).
    pub factor: Vec<f64>,
    /// `k_i = p_i / rho_i` of the density solve (accumulated, warm start).
    pub kappa: Vec<f64>,
    /// `kv_i` of the divergence solve (accumulated, warm start).
    pub kappa_v: Vec<f64>,
    /// The increment of the current iteration.
    pub dk: Vec<f64>,
    /// The residual of the current velocities (`Drho_i/Dt` based).
    pub rate: Vec<f64>,
    /// The velocities after the current iteration's pressure update
    /// (swapped with the state's; the walls' entries are the walls' fixed
    /// velocities).
    pub vel_next: [Vec<f64>; D],
    /// `k_j / rho_j` (fluid) or `kw_b / rho0` (walls) of the current
    /// pressure update.
    pub kr: Vec<f64>,
    /// Wall `k` applied so far in the current solve.
    pub kw: Vec<f64>,
    /// Whether the particle has enough neighbours for the divergence solve.
    pub interior: Vec<bool>,
    /// `1 / rho_i` (the walls' `1 / rho0`), set with the densities.
    pub inv_rho: Vec<f64>,
    /// `sum_b F_ib (x_i - x_b)` over the walls `b` of each fluid particle
    /// (the walls' share of its density rate, `v_i` times this: they are
    /// at rest), set with the densities.
    pub wall_gradient: [Vec<f64>; D],
    /// The continuity density of the last density solve, `rho_i + dt
    /// Drho_i/Dt` ([`SurfaceDensity::Continuity`] only, else empty; kept
    /// between steps).
    pub rho_continuity: Vec<f64>,
    /// Whether a wall particle is dry ([`dry_walls`]; per particle, with
    /// [`SurfaceDensity::Continuity`] only, else empty).
    pub dry: Vec<bool>,
    /// Partial sums of the residual means, one per block of
    /// [`SUM_BLOCK`] fluid particles.
    partial: Vec<f64>,
    /// Scratch of the half sweeps.
    pub scatter: Scatter,
    /// The current solve's [`wall_weights`], per active wall.
    wall_weights: Vec<[f64; 2]>,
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

impl<const D: usize> Default for Buffers<D> {
    fn default() -> Self {
        Buffers::new(0)
    }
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
            vel_next: std::array::from_fn(|_| vec![0.0; n]),
            kr: vec![0.0; n],
            kw: vec![0.0; n],
            interior: vec![false; n],
            inv_rho: vec![0.0; n],
            wall_gradient: std::array::from_fn(|_| vec![0.0; n]),
            rho_continuity: Vec::new(),
            dry: Vec::new(),
            partial: Vec::new(),
            scatter: Scatter::default(),
            wall_weights: Vec::new(),
        }
    }

    /// Applies the fluid's cell sort (`cells`, over the first particles)
    /// to the fields that persist between steps (the warm starts).
    pub fn permute(&mut self, cells: &CellList<D>, scratch: &mut Vec<f64>) {
        cells.permute_prefix(&mut self.kappa, scratch);
        cells.permute_prefix(&mut self.kappa_v, scratch);
        if !self.rho_continuity.is_empty() {
            cells.permute_prefix(&mut self.rho_continuity, scratch);
        }
    }

    /// Applies the walls' one-time cell sort (`walls`, over the particles
    /// from `nf` on) to the same fields.
    pub fn permute_walls(&mut self, walls: &CellList<D>, nf: usize, scratch: &mut Vec<f64>) {
        walls.permute_prefix(&mut self.kappa[nf..], scratch);
        walls.permute_prefix(&mut self.kappa_v[nf..], scratch);
    }
}

/// Densities `rho_i = sum_j m W_ij` of the fluid (self, fluid and walls;
/// the walls keep `rho0`; at the free surface under
/// [`SurfaceDensity::Continuity`] at least `Buffers::rho_continuity`),
/// their inverses (`Buffers::inv_rho`), the factors `alpha_i` and the
/// interior flags. One half sweep over the fluid's pairs
/// ([`scatter_sweep`]), then a pass over the fluid with its walls' pairs.
pub fn densities_and_factors<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &mut [f64],
    b: &mut Buffers<D>,
) {
    let w0 = g.kernel.w0();
    let nf = g.nf();
    let continuity = ph.holds_surface();
    // `h |sum_j V_j grad W_ij| > SURFACE_GRADIENT` with `V = m / rho0`.
    let surface = (SURFACE_GRADIENT * ph.rho0 / g.kernel.h()).powi(2);
    let m = ph.m;
    // The fluid pairs' sums, [`DENSITY_SUMS`] per particle: `W`, the count,
    // `|m grad W|^2`, `m grad W` (antisymmetric).
    scatter_sweep(
        g,
        &mut b.scatter,
        |_| ((), [0.0; DENSITY_SUMS]),
        |_, _, _, w, _, grad| {
            let mut ci = [w, f64::from(u8::from(w > 0.0)), 0.0, 0.0, 0.0, 0.0];
            for k in 0..D {
                ci[3 + k] = m * grad[k];
                ci[2] += ci[3 + k] * ci[3 + k];
            }
            let mut cj = ci;
            for k in 0..D {
                cj[3 + k] = -ci[3 + k];
            }
            (ci, cj)
        },
    );
    let sc = &b.scatter;
    let rho_c = &b.rho_continuity;
    let wall_gradient: [DisjointWrites<f64>; D] =
        b.wall_gradient.each_mut().map(|v| DisjointWrites::new(v));
    rho[..nf]
        .par_iter_mut()
        .zip(b.factor[..nf].par_iter_mut())
        .zip(b.interior[..nf].par_iter_mut())
        .enumerate()
        .for_each(|(i, ((r, fac), inside))| {
            let t = sc.total::<DENSITY_SUMS>(i);
            let mut sum_w = w0 + t[0];
            let mut count = 1 + t[1] as usize;
            let sq = t[2];
            let mut grad: [f64; D] = std::array::from_fn(|k| t[3 + k]);
            let mut gw = [0.0; D];
            g.for_walls(i, |_, _, w, _, gr| {
                sum_w += w;
                // A dry wall's pairs are zeroed ([`Pairs::drop_walls`]).
                count += usize::from(w > 0.0);
                for k in 0..D {
                    grad[k] += m * gr[k];
                    gw[k] += gr[k];
                }
            });
            for (out, v) in wall_gradient.iter().zip(gw) {
                // SAFETY: entry i of each axis is written by this task only.
                unsafe { out.write(i, v) };
            }
            *r = m * sum_w;
            let g2: f64 = grad.iter().map(|x| x * x).sum();
            if continuity && g2 > surface {
                *r = r.max(rho_c[i]);
            }
            let den = g2 + sq;
            *fac = if den > 1e-12 * ph.rho0 * ph.rho0 / (g.kernel.h() * g.kernel.h()) {
                1.0 / den
            } else {
                0.0
            };
            *inside = count >= ph.min_neighbours;
        });
    b.inv_rho[..nf]
        .par_iter_mut()
        .zip(rho[..nf].par_iter())
        .with_min_len(LIGHT_PASS_MIN_LEN)
        .for_each(|(q, r)| *q = 1.0 / r);
    b.inv_rho[nf..].fill(1.0 / ph.rho0);
}

/// Sums per fluid particle of [`densities_and_factors`]' half sweep (3 +
/// the largest `D`).
const DENSITY_SUMS: usize = 6;

/// Adami's wall pressure in `k` units from the fluid's total `k`:
/// `k_b = sum_f (k_f + g . (x_b - x_f)) W_bf / sum_f W_bf` (the `g` term
/// in the density solve only; clamped at 0 with a free surface), for the
/// active walls. Keeps the value in `applied` (`reset`:
/// the start of a solve, nothing applied yet) and writes the change since
/// the last call, over `rho0`, into `kr`, so that the velocity updates
/// stay exact increments. The weights and the `g` term are the solve's
/// ([`wall_weights`]). One parallel sweep over the active walls' rows, 2
/// flops per pair.
fn wall_kappa<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    (k, weights): (&[f64], &[[f64; 2]]),
    reset: bool,
    applied: &mut [f64],
    kr: &mut [f64],
) {
    let (ap, out) = (DisjointWrites::new(applied), DisjointWrites::new(kr));
    g.for_active_walls(|n, b, row, ws| {
        let sk: f64 = row
            .iter()
            .zip(ws)
            .map(|(&j, &w)| w as f64 * at(k, j as usize))
            .sum();
        let [inv_sw, hydro] = weights[n];
        let mut kb = sk * inv_sw + hydro;
        if ph.free_surface {
            kb = kb.max(0.0);
        }
        // SAFETY: active walls are distinct: entry `b` of `applied` and
        // `kr` is read and written by this task only.
        let before = if reset { 0.0 } else { unsafe { ap.read(b) } };
        unsafe {
            ap.write(b, kb);
            out.write(b, (kb - before) / ph.rho0);
        }
    });
}

/// The parts of Adami's extrapolation ([`extrapolated_k`]) that stay the
/// same through a solve, per active wall `b` (in [`Pairs`]' order): `1 /
/// sum_f W_bf` (0 without neighbours) and, where `hydrostatic`, `sum_f g
/// . (x_b - x_f) W_bf / sum_f W_bf` (else 0). One parallel sweep over the
/// active walls' rows, about 8 flops per pair, once per solve instead of
/// once per iteration.
fn wall_weights<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    hydrostatic: bool,
    out: &mut Vec<[f64; 2]>,
) {
    out.resize(g.pairs.active.len(), [0.0; 2]);
    let o = DisjointWrites::new(&mut out[..]);
    g.for_active_walls(|n, b, row, ws| {
        let xb = g.point(b);
        let (mut sw, mut sg) = (0.0, 0.0);
        for (&j, &w) in row.iter().zip(ws) {
            let w = w as f64;
            sw += w;
            if hydrostatic {
                let dx = g.cells.delta(&xb, &g.point(j as usize));
                sg += w * (0..D).map(|a| ph.g[a] * dx[a]).sum::<f64>();
            }
        }
        let v = if sw > 0.0 {
            [1.0 / sw, sg / sw]
        } else {
            [0.0; 2]
        };
        // SAFETY: entry `n` is written by this task only.
        unsafe { o.write(n, v) };
    });
}

/// Adami's extrapolation of `k` to wall `b` from its fluid neighbours
/// `row` (kernel values `ws`): `sum_f (k_f + g . (x_b - x_f)) W_bf / sum_f
/// W_bf`, without the `g` term unless `hydrostatic`, 0 without neighbours;
/// not clamped. About 8 flops per pair.
#[inline]
fn extrapolated_k<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    (b, row, ws): (usize, &[u32], &[f32]),
    k: impl Fn(usize) -> f64,
    hydrostatic: bool,
) -> f64 {
    let xb = g.point(b);
    let (mut sw, mut sk) = (0.0, 0.0);
    for (&j, &w) in row.iter().zip(ws) {
        let (j, w) = (j as usize, w as f64);
        let gd: f64 = if hydrostatic {
            let dx = g.cells.delta(&xb, &g.point(j));
            (0..D).map(|a| ph.g[a] * dx[a]).sum()
        } else {
            0.0
        };
        sw += w;
        sk += w * (k(j) + gd);
    }
    if sw > 0.0 {
        sk / sw
    } else {
        0.0
    }
}

/// `v_next_i = v_i - dt [sum_j m (kr_i + kr_j) grad W_ij]` for the fluid,
/// `kr` in `k / rho` units for every particle (the walls' `kw_b / rho0`):
/// the symmetric pressure force of the fluid's and walls' `k` (totals or
/// increments). One half sweep over the fluid's pairs ([`scatter_sweep`],
/// about 7 flops per pair on the stored gradients), the walls' pairs from the fluid's rows, then
/// a pass that adds the velocity update; the velocity buffers are swapped.
fn apply_pressure<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    kr: &[f64],
    dt: f64,
    (vel, next): (&mut [Vec<f64>; D], &mut [Vec<f64>; D]),
    sc: &mut Scatter,
) {
    let nf = g.nf();
    let c = -dt * ph.m;
    let walls = |i: usize| {
        let ki = kr[i];
        let mut a = [0.0; D];
        g.for_walls(i, |j, _, _, _, grad| {
            let s = ki + at(kr, j);
            for x in 0..D {
                a[x] += s * grad[x];
            }
        });
        (ki, a)
    };
    // The pair's force on `j` is minus that on `i`.
    scatter_sweep(g, sc, walls, move |&ki, j, _, _, _, grad| {
        let s = ki + at(kr, j);
        let c: [f64; D] = std::array::from_fn(|x| s * grad[x]);
        (c, c.map(|v| -v))
    });
    let sc = &*sc;
    let out: [DisjointWrites<f64>; D] = next.each_mut().map(|v| DisjointWrites::new(v));
    let v = &*vel;
    (0..nf).into_par_iter().for_each(|i| {
        let a = sc.total::<D>(i);
        for x in 0..D {
            // SAFETY: entry i of each axis is written by this task only.
            unsafe { out[x].write(i, v[x][i] + c * a[x]) };
        }
    });
    for (v, n) in vel.iter_mut().zip(next.iter_mut()) {
        std::mem::swap(v, n);
    }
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

/// The residual `e_i` of `vel` into `rate` for the fluid: `rho_i + dt
/// Drho_i/Dt - rho0` (density) or `Drho_i/Dt` of the interior particles,
/// 0 elsewhere (divergence); returns the mean over the fluid of
/// [`Physics::residual`]'s measure of `e_i` (with a free surface
/// `max(e_i, 0)`, or `|e_i|` where `kappa_i > 0` or `e_i > 0`; `|e_i|`
/// everywhere otherwise), over `rho0`. `Drho_i/Dt = sum_j m (v_i - v_j)
/// . grad W_ij`: one half sweep over the fluid's pairs ([`scatter_sweep`],
/// about 6 flops per pair on the stored gradients); the walls, at rest, add `m v_i .
/// Buffers::wall_gradient` (`D` products) without a visit of their pairs
/// (7-9 % of the pairs on the 3D dam break at 1e4 fluid particles, where
/// a step took 2-4 % less time, eight and six alternating runs); then a
/// pass for `e_i` and the sum, in fixed blocks of [`SUM_BLOCK`] particles
/// added in order.
#[allow(clippy::too_many_arguments)]
fn residual<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    dt: f64,
    target: Target,
    kappa: &[f64],
    interior: &[bool],
    (vel, wall_gradient): (&[Vec<f64>; D], &[Vec<f64>; D]),
    (rate, partial): (&mut [f64], &mut Vec<f64>),
    sc: &mut Scatter,
) -> f64 {
    let nf = g.nf();
    let compression = ph.free_surface && ph.residual == Residual::Compression;
    let walls = |i: usize| {
        let vi: [f64; D] = std::array::from_fn(|a| vel[a][i]);
        let w = (0..D).map(|k| vi[k] * wall_gradient[k][i]).sum();
        (vi, [w])
    };
    // Symmetric: the pair adds the same to both rates.
    let vs: [&[f64]; D] = std::array::from_fn(|k| &vel[k][..]);
    scatter_sweep(g, sc, walls, move |vi, j, _, _, _, grad| {
        let mut dot = 0.0;
        for k in 0..D {
            dot += (vi[k] - at(vs[k], j)) * grad[k];
        }
        ([dot], [dot])
    });
    let sc = &*sc;
    partial.resize(nf.div_ceil(SUM_BLOCK), 0.0);
    rate[..nf]
        .par_chunks_mut(SUM_BLOCK)
        .zip(partial.par_iter_mut())
        .enumerate()
        .for_each(|(c, (rates, sum))| {
            let mut s = 0.0;
            for (o, r) in rates.iter_mut().enumerate() {
                let i = c * SUM_BLOCK + o;
                let dr = ph.m * sc.total::<1>(i)[0];
                let e = match target {
                    Target::Density => rho[i] + dt * dr - ph.rho0,
                    Target::Divergence if interior[i] => dr,
                    Target::Divergence => 0.0,
                };
                *r = e;
                if compression {
                    s += e.max(0.0);
                } else if !ph.free_surface || kappa[i] > 0.0 || e > 0.0 {
                    s += e.abs();
                }
            }
            *sum = s;
        });
    partial.iter().sum::<f64>() / (ph.n_fluid.max(1) as f64 * ph.rho0)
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
    let nf = g.nf();
    let inside = &b.interior;
    k[..nf]
        .par_iter_mut()
        .zip(b.kr[..nf].par_iter_mut())
        .enumerate()
        .for_each(|(i, (k, q))| {
            if target == Target::Divergence && !inside[i] {
                *k = 0.0;
            } else if ph.free_surface {
                *k = k.max(0.0);
            }
            *q = *k / rho[i];
        });
    apply_and_measure(g, ph, rho, dt, target, true, k, b, vel)
}

/// The walls' `k` from the fluid's `k` (from zero with `reset`, else the
/// change since the last call), the velocity update of the `k / rho` in
/// `b.kr` (the fluid's, set by the caller, and the walls'), then the
/// residual into `b.rate`; returns its mean. One sweep over the active
/// walls' pairs, two over the fluid's pairs.
#[allow(clippy::too_many_arguments)]
fn apply_and_measure<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    dt: f64,
    target: Target,
    reset: bool,
    k: &[f64],
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> f64 {
    wall_kappa(g, ph, (k, &b.wall_weights), reset, &mut b.kw, &mut b.kr);
    let sc = &mut b.scatter;
    apply_pressure(g, ph, &b.kr, dt, (vel, &mut b.vel_next), sc);
    residual(
        g,
        ph,
        rho,
        dt,
        target,
        k,
        &b.interior,
        (vel, &b.wall_gradient),
        (&mut b.rate, &mut b.partial),
        sc,
    )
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
/// iteration: four parallel passes: the update of `k` with its `k / rho`
/// (O(fluid)), one sweep over the active walls' pairs, two over the
/// fluid's pairs (the velocity update, the residual and its mean).
#[allow(clippy::too_many_arguments)]
fn iterate<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    rho: &[f64],
    dt: f64,
    target: Target,
    (tol, min_it, max_it): (f64, usize, usize),
    mut err: f64,
    set: &Settings,
    k: &mut [f64],
    b: &mut Buffers<D>,
    vel: &mut [Vec<f64>; D],
) -> (usize, f64) {
    let nf = g.nf();
    let s = target.scale(dt);
    let chebyshev = set.iteration == Iteration::Chebyshev;
    let (lo, hi) = set.spectrum;
    let (theta, delta) = (0.5 * (hi + lo), 0.5 * (hi - lo));
    let sigma = theta / delta;
    let mut rho_k = 1.0 / sigma;
    let mut it = 0;
    while (err > tol || it < min_it) && it < max_it {
        // Weights of the residual's Jacobi increment and of the previous
        // increment.
        let (w_res, w_prev) = if !chebyshev {
            (relaxation(hi), 0.0)
        } else if it == 0 {
            (1.0 / theta, 0.0)
        } else {
            let next = 1.0 / (2.0 * sigma - rho_k);
            let w = (2.0 * next / delta, next * rho_k);
            rho_k = next;
            w
        };
        // The projected update `k_i <- k_i + w_res rho_i alpha_i e_i / s +
        // w_prev dk_i` (clamped at 0 with a free surface), the increment
        // applied into `dk` (the previous one on entry) and over `rho_i`
        // into `kr`: O(fluid), about 8 flops per particle.
        let (factor, err_i) = (&b.factor, &b.rate);
        k[..nf]
            .par_iter_mut()
            .zip(b.dk[..nf].par_iter_mut())
            .zip(b.kr[..nf].par_iter_mut())
            .enumerate()
            .for_each(|(i, ((k, d), q))| {
                let mut next = *k + w_res * rho[i] * factor[i] * err_i[i] / s + w_prev * *d;
                if ph.free_surface {
                    next = next.max(0.0);
                }
                *d = next - *k;
                *k = next;
                *q = *d / rho[i];
            });
        err = apply_and_measure(g, ph, rho, dt, target, false, k, b, vel);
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
    let out = solve(g, ph, set, rho, dt, Target::Density, stop, b, vel);
    if ph.holds_surface() {
        // The residual is `rho*_i - rho0` of the final velocities.
        let nf = g.nf();
        b.rho_continuity[..nf]
            .par_iter_mut()
            .zip(b.rate[..nf].par_iter())
            .for_each(|(r, e)| *r = ph.rho0 + e);
    }
    out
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
    let tol = set.divergence_tolerance.unwrap_or(DIVERGENCE_PER_STEP / dt);
    let stop = (tol, 1, set.max_divergence_iterations);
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
    // The walls' velocities (fixed) in the swapped buffer too.
    let nf = g.nf();
    for (n, v) in b.vel_next.iter_mut().zip(vel.iter()) {
        if n.len() != v.len() {
            n.clone_from(v);
        }
        debug_assert!(n[nf..] == v[nf..]);
    }
    // The walls are at rest ([`residual`] leaves their pairs out of the density rate).
    debug_assert!(vel.iter().all(|v| v[nf..].iter().all(|&x| x == 0.0)));
    wall_weights(g, ph, target == Target::Density, &mut b.wall_weights);
    let mut k = std::mem::take(target.kappa(b));
    let err = warm_start(g, ph, rho, dt, target, &mut k, b, vel);
    let out = iterate(g, ph, rho, dt, target, stop, err, set, &mut k, b, vel);
    *target.kappa(b) = k;
    out
}

/// Flags in `b.dry` the dry walls under a free surface: the active walls
/// whose Adami pressure extrapolated from the density solve's `k`
/// (`b.kappa`, clamped at 0) with the hydrostatic term
/// ([`extrapolated_k`]) is negative (the wall lies above the hydrostatic
/// extension of the surface, where the mirrored fluid would be vacuum) and
/// that lie farther than `near` from every fluid particle
/// ([`DRY_WALL_DISTANCE`] spacings). Every other flag is cleared.
/// [`Pairs::drop_walls`] then leaves them out of the sums, as
/// [`super::wcsph`] does: a particle at the top of a side wall sees what
/// the interior's top row sees, nothing above it. With the dry walls in
/// the sums the top corners of the 2D tank were pushed down and away from
/// the side walls (0.11 dx by t = 0.25) and started a sloshing wave.
/// O(fluid + walls) to clear, one parallel sweep over the active walls'
/// rows (about 8 flops per pair, and a distance per pair of the walls
/// with a negative pressure).
pub fn dry_walls<const D: usize>(g: &Geometry<D>, ph: &Physics<D>, near: f64, b: &mut Buffers<D>) {
    b.dry.par_iter_mut().for_each(|d| *d = false);
    let (k, out) = (&b.kappa, DisjointWrites::new(&mut b.dry));
    g.for_active_walls(|_, w, row, ws| {
        if extrapolated_k(g, ph, (w, row, ws), |j| k[j].max(0.0), true) >= 0.0 {
            return;
        }
        let xb = g.point(w);
        let far = row.iter().all(|&j| {
            let d = g.cells.delta(&xb, &g.point(j as usize));
            d.iter().map(|x| x * x).sum::<f64>() > near * near
        });
        if far {
            // SAFETY: active walls are distinct, each written by one task.
            unsafe { out.write(w, true) };
        }
    });
}

/// Adami's no-slip velocity of the active walls into `vw`, `vw_b = 2 v_b -
/// sum_f v_f W_bf / sum_f W_bf` (other entries untouched). One parallel
/// sweep over the active walls' rows.
pub fn wall_velocity<const D: usize>(g: &Geometry<D>, vel: &[Vec<f64>; D], vw: &mut [Vec<f64>; D]) {
    let out: [DisjointWrites<f64>; D] = vw.each_mut().map(|v| DisjointWrites::new(v));
    g.for_active_walls(|_, b, row, ws| {
        let mut sw = 0.0;
        let mut sv = [0.0; D];
        for (&j, &w) in row.iter().zip(ws) {
            let w = w as f64;
            sw += w;
            for a in 0..D {
                sv[a] += w * vel[a][j as usize];
            }
        }
        for a in 0..D {
            let v = 2.0 * vel[a][b] - if sw > 0.0 { sv[a] / sw } else { 0.0 };
            // SAFETY: active walls are distinct, each written by one task.
            unsafe { out[a].write(b, v) };
        }
    });
}

/// Non-pressure accelerations of the fluid into `acc` (walls: untouched):
/// gravity, Morris laminar viscosity (walls through their no-slip velocity
/// `vw`) and Monaghan's artificial viscosity with signal speed `c_av`, as
/// in [`super::wcsph`]. Returns the largest |acceleration|. One sweep over
/// the pairs, about 25 flops and one division per pair: the viscous
/// factor `(rho_i + rho_j) / (rho_i rho_j)` is `1/rho_i + 1/rho_j` from
/// `inv_rho`, the artificial viscosity's two divisions are one, and it is
/// evaluated branch-free (approaching or not is a coin flip per pair): on
/// the 3D dam break at 1e4 particles the sweep (with the walls' no-slip
/// velocities) took 3.0-3.2 ms instead of 5.4-5.5 with the branch and
/// three divisions, 2 threads (before the half sweep, [`scatter_sweep`]).
/// Without viscosity ([`Physics::viscous`]) the body force alone,
/// O(fluid).
pub fn non_pressure<const D: usize>(
    g: &Geometry<D>,
    ph: &Physics<D>,
    vel: &[Vec<f64>; D],
    vw: &[Vec<f64>; D],
    (rho, inv_rho): (&[f64], &[f64]),
    (acc, sc): (&mut [[f64; D]], &mut Scatter),
) -> f64 {
    let h = g.kernel.h();
    let eps = 0.01 * h * h;
    let nf = g.nf();
    // Monaghan: -m Pi_ij F with Pi_ij = -alpha c mu / rho_avg for
    // approaching pairs, mu = h v_ij . x_ij / (r^2 + eps), rho_avg =
    // (rho_i + rho_j) / 2: 2 m alpha c h min(v.x, 0) F / ((r^2 + eps)
    // (rho_i + rho_j)).
    let c_av = 2.0 * ph.m * ph.alpha * ph.c_av * h;
    let c_visc = ph.m * ph.nu;
    if !ph.viscous() {
        // Inviscid: gravity alone, no sweep (O(fluid)).
        acc[..nf]
            .par_iter_mut()
            .with_min_len(LIGHT_PASS_MIN_LEN)
            .for_each(|a| *a = ph.g);
        return ph.g.iter().map(|x| x * x).sum::<f64>().sqrt();
    }
    let vs: [&[f64]; D] = std::array::from_fn(|k| &vel[k][..]);
    let wv: [&[f64]; D] = std::array::from_fn(|k| &vw[k][..]);
    // The acceleration of `i` by `j`, from the laminar relative velocity
    // `vij` and the artificial viscosity's `vdx = v_ij . x_ij`.
    let pair =
        move |(ri, inv_ri): (f64, f64), j: usize, d: [f64; D], f: f64, vij: [f64; D], vdx: f64| {
            let visc = c_visc * (inv_ri + at(inv_rho, j)) * f;
            let r2: f64 = d.iter().map(|x| x * x).sum();
            let av = c_av * vdx.min(0.0) * f / ((r2 + eps) * (ri + at(rho, j)));
            std::array::from_fn::<f64, D, _>(|k| av * d[k] + visc * vij[k])
        };
    let row = |i: usize| {
        let vi: [f64; D] = std::array::from_fn(|a| vs[a][i]);
        let own = (rho[i], inv_rho[i]);
        let mut a = [0.0; D];
        g.for_walls(i, |j, d, _, f, _| {
            // A wall: at rest in the artificial viscosity, its no-slip
            // velocity in the laminar one.
            let vdx: f64 = (0..D).map(|k| vi[k] * d[k]).sum();
            let vij: [f64; D] = std::array::from_fn(|k| vi[k] - at(wv[k], j));
            let c = pair(own, j, d, f, vij, vdx);
            for k in 0..D {
                a[k] += c[k];
            }
        });
        ((vi, own), a)
    };
    // The pair's force on `j` is minus that on `i`.
    scatter_sweep(g, sc, row, move |&(vi, own), j, d, _, f, _| {
        let vij: [f64; D] = std::array::from_fn(|k| vi[k] - at(vs[k], j));
        let vdx: f64 = (0..D).map(|k| vij[k] * d[k]).sum();
        let c = pair(own, j, d, f, vij, vdx);
        (c, c.map(|v| -v))
    });
    let sc = &*sc;
    acc[..nf]
        .par_iter_mut()
        .enumerate()
        .map(|(i, out)| {
            let t = sc.total::<D>(i);
            *out = std::array::from_fn(|k| ph.g[k] + t[k]);
            out.iter().map(|x| x * x).sum::<f64>()
        })
        .reduce(|| 0.0, f64::max)
        .sqrt()
}

/// The reported pressure: the raw `p = rho (k + kv)` of the fluid
/// averaged over each particle's fluid neighbours by a kernel-weighted
/// linear least-squares fit (value and gradient at `x_i`, weights `W_ij`,
/// the particle itself included), which reproduces a linear field exactly,
/// at walls and the free surface too, and removes the modes the pressure
/// operator cannot see. Its plane-wave symbol `sum_j grad W_j sin(q . x_j)`
/// vanishes wherever every `sin(q . x_j)` does: at `q = (0, pi/dx)`,
/// alternate layers of pressure, and at the lattice's other corners; such
/// a `k` moves no particle, so the solves leave it as it comes. On the 2D
/// tank at h/dx = 1.5 it stood at +-1.9 % of rho0 g H between layers near
/// the surface (layer means at t = 2 alternating from -0.1/-0.4 % at the
/// bottom to +1.9/-1.9 % below the surface), and filtering the warm start
/// did not remove it (each solve makes it anew). The kernel average keeps
/// 6.9 % of the layer mode (Wendland C2 at 1.5 in 2D; 2.6 % of the
/// checkerboard). The particles' dynamics use the raw `k`: the filter is
/// the output's. Falls back to the plain kernel average where the fit is
/// singular (too few neighbours). Cost: one half sweep over the fluid's
/// pairs ([`scatter_sweep`]), `2 (D + 1)^2` products per pair, and a `(D +
/// 1)`-square solve per particle.
pub fn reported_pressure<const D: usize>(g: &Geometry<D>, raw: &[f64]) -> Vec<f64> {
    let nf = g.nf();
    let (w0, inv_h) = (g.kernel.w0(), 1.0 / g.kernel.h());
    let n = D + 1;
    // Per particle the moments `m` (4 x 4, row-major) and the right-hand
    // side `r` (4) of its fit, from the fluid pairs. The basis at the
    // neighbour `(1, (x_j - x_i) / h)` flips its linear part from one end
    // of the pair to the other.
    let mut sc = Scatter::default();
    scatter_sweep(
        g,
        &mut sc,
        |i| (raw[i], [0.0; 20]),
        |&pi, j, d, w, _, _| {
            let mut e = [1.0, 0.0, 0.0, 0.0];
            for a in 0..D {
                e[a + 1] = -d[a] * inv_h;
            }
            let flip = |a: usize| if a == 0 { 1.0 } else { -1.0 };
            let (mut ci, mut cj) = ([0.0; 20], [0.0; 20]);
            for a in 0..n {
                ci[16 + a] = w * raw[j] * e[a];
                cj[16 + a] = w * pi * e[a] * flip(a);
                for b in 0..n {
                    ci[4 * a + b] = w * e[a] * e[b];
                    cj[4 * a + b] = ci[4 * a + b] * flip(a) * flip(b);
                }
            }
            (ci, cj)
        },
    );
    (0..nf)
        .into_par_iter()
        .map(|i| {
            let t = sc.total::<20>(i);
            let mut m: [[f64; 4]; 4] =
                std::array::from_fn(|a| std::array::from_fn(|b| t[4 * a + b]));
            let mut r: [f64; 4] = std::array::from_fn(|a| t[16 + a]);
            m[0][0] += w0;
            r[0] += w0 * raw[i];
            let shepard = r[0] / m[0][0];
            solve_small(&mut m, &mut r, n).unwrap_or(shepard)
        })
        .collect()
}

/// Solves the `n x n` system `m x = r` (`n <= 4`) by Gaussian elimination
/// with partial pivoting and returns `x_0`; `None` when a pivot falls below
/// `1e-8` of the largest diagonal entry.
fn solve_small(m: &mut [[f64; 4]; 4], r: &mut [f64; 4], n: usize) -> Option<f64> {
    let scale = (0..n).map(|a| m[a][a].abs()).fold(0.0, f64::max);
    for c in 0..n {
        let p = (c..n).max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))?;
        if m[p][c].abs() <= 1e-8 * scale {
            return None;
        }
        m.swap(c, p);
        r.swap(c, p);
        let (pivot_row, rest) = m.split_at_mut(c + 1);
        let pivot = &pivot_row[c];
        for (a, row) in rest[..n - c - 1].iter_mut().enumerate() {
            let f = row[c] / pivot[c];
            for (x, y) in row[c..n].iter_mut().zip(&pivot[c..n]) {
                *x -= f * y;
            }
            r[c + 1 + a] -= f * r[c];
        }
    }
    for c in (0..n).rev() {
        let mut v = r[c];
        for b in c + 1..n {
            v -= m[c][b] * r[b];
        }
        r[c] = v / m[c][c];
    }
    Some(r[0])
}

/// Spectral radius of the pressure operator over its Jacobi diagonal on
/// the full lattice of spacing `dx` (equal masses and densities): a plane
/// wave `k_j = exp(i q . x_j)` is an eigenvector with eigenvalue
/// `|sum_j sin(q . x_j) grad W(x_j)|^2 / sum_j |grad W(x_j)|^2` (the
/// double sum `sum_j m (k_i + k_j) grad W_ij` of the velocity update and
/// `sum_j m (v_i - v_j) . grad W_ij` of the density rate each turn the wave
/// into `sum_j sin(q . x_j) grad W_j`; the lattice's `sum_j grad W_j` is 0).
/// The maximum over a grid of `q` in `[0, pi/dx]^D` (the symbol is even in
/// each component) with non-increasing components (it is symmetric under
/// exchanging axes): 3.34 for Wendland C2 at h/dx = 1.5 in 2D, 5.67 at
/// 2.0, 8.78 at 2.5; 4.20 at 1.3 in 3D. Cost: O(q grid x neighbours),
/// once per scene: 1540 x 80 sines in 3D at h/dx = 1.3 (1.6 ms; at 2.5,
/// 1540 x 485 in 10 ms).
pub fn lattice_spectral_radius<const D: usize>(kernel: &FixedKernel, dx: f64) -> f64 {
    let mut nodes: Vec<([f64; D], [f64; D])> = Vec::new();
    let mut diag = 0.0;
    for_lattice_neighbours::<D>(kernel, dx, |x| {
        let (_, f) = kernel.w_and_grad(x.iter().map(|v| v * v).sum::<f64>().sqrt());
        let grad = x.map(|v| f * v);
        diag += grad.iter().map(|v| v * v).sum::<f64>();
        nodes.push((x, grad));
    });
    if diag == 0.0 {
        return 1.0;
    }
    let per_axis: usize = if D <= 2 { 64 } else { 20 };
    let step = std::f64::consts::PI / dx / (per_axis - 1) as f64;
    (0..per_axis.pow(D as u32))
        .map(|m| digits::<D>(m, per_axis))
        .filter(|idx| idx.windows(2).all(|w| w[0] >= w[1]))
        .map(|idx| {
            let q = idx.map(|k| k as f64 * step);
            let mut s = [0.0; D];
            for (x, grad) in &nodes {
                let phase: f64 = (0..D).map(|a| q[a] * x[a]).sum();
                let sn = phase.sin();
                for a in 0..D {
                    s[a] += sn * grad[a];
                }
            }
            s.iter().map(|v| v * v).sum::<f64>() / diag
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;
    use crate::core::sph_kernels::KernelKind;

    /// `nf + nw` particles uniform in the unit box, the first half of the
    /// fluid (`nf`) instead clustered around its centre when `clustered`
    /// (clamped into the box, or wrapped along a periodic axis).
    fn random_particles<const D: usize>(
        (nf, nw): (usize, usize),
        periodic: [bool; D],
        clustered: bool,
        rng: &mut SplitMix64,
    ) -> [Vec<f64>; D] {
        let mut pos: [Vec<f64>; D] = std::array::from_fn(|_| vec![0.0; nf + nw]);
        for k in 0..nf + nw {
            for (a, x) in pos.iter_mut().enumerate() {
                let v = if clustered && k < nf / 2 {
                    0.5 + 0.05 * rng.normal()
                } else {
                    rng.uniform(0.0, 1.0)
                };
                x[k] = if periodic[a] {
                    v.rem_euclid(1.0)
                } else {
                    v.clamp(0.0, 1.0)
                };
            }
        }
        pos
    }

    /// [`random_particles`] sorted ([`sort_fluid_and_walls`]) and their
    /// pairs: positions, the fluid's cells and the pairs.
    fn random_pairs<const D: usize>(
        (nf, nw): (usize, usize),
        kernel: FixedKernel,
        periodic: [bool; D],
        clustered: bool,
        rng: &mut SplitMix64,
    ) -> ([Vec<f64>; D], CellList<D>, Pairs) {
        let mut pos = random_particles((nf, nw), periodic, clustered, rng);
        let cells = CellList::new([0.0; D], [1.0; D], kernel.radius(), periodic).unwrap();
        let (fluid, walls) = sort_fluid_and_walls(&mut pos, nf, cells);
        let mut pairs = Pairs::default();
        pairs.build(&pos, nf, &fluid, &walls, kernel);
        (pos, fluid, pairs)
    }

    impl<'a, const D: usize> Geometry<'a, D> {
        fn new(
            pos: &'a [Vec<f64>; D],
            pairs: &'a Pairs,
            cells: &'a CellList<D>,
            k: FixedKernel,
        ) -> Self {
            Geometry {
                pos,
                pairs,
                cells,
                kernel: k,
            }
        }
    }

    /// The fluid (`0..nf`) and the walls (`nf..`) of `pos` sorted on
    /// `cells` apart and permuted, as the solver keeps them: their cell
    /// lists (in adopted order).
    fn sort_fluid_and_walls<const D: usize>(
        pos: &mut [Vec<f64>; D],
        nf: usize,
        cells: CellList<D>,
    ) -> (CellList<D>, CellList<D>) {
        let (mut fluid, mut walls) = (cells.clone(), cells);
        let mut scratch = Vec::new();
        fluid.sort_slices(std::array::from_fn(|a| &pos[a][..nf]));
        for x in pos.iter_mut() {
            fluid.permute_prefix(x, &mut scratch);
        }
        fluid.adopt_order();
        walls.sort_slices(std::array::from_fn(|a| &pos[a][nf..]));
        for x in pos.iter_mut() {
            walls.permute_prefix(&mut x[nf..], &mut scratch);
        }
        walls.adopt_order();
        (fluid, walls)
    }

    /// Builds [`Pairs`] for `nf` fluid and `nw` wall particles in the unit
    /// box (uniform, or with half the fluid in a cluster of radius about
    /// 0.05 about the centre), cell-sorted as the liquid sorts them, and
    /// checks every row against brute force over all particles: the same
    /// neighbours within the support (minimum image on periodic axes),
    /// each with `W` and `F` of the kernel at its distance; and every
    /// active wall's row lists exactly the fluid particles that have it as
    /// a neighbour, in increasing index, with their `W`.
    fn check_pairs<const D: usize>(periodic: [bool; D], reach: usize, clustered: bool) {
        let (nf, nw) = (700, 400);
        let kernel = FixedKernel::new(KernelKind::WendlandC2, D, 0.05);
        let radius = kernel.radius();
        let mut rng = SplitMix64::new(11 + reach as u64 + u64::from(clustered));
        let mut pos = random_particles((nf, nw), periodic, clustered, &mut rng);
        let cells = CellList::with_reach([0.0; D], [1.0; D], radius, periodic, reach).unwrap();
        let (fluid, walls) = sort_fluid_and_walls(&mut pos, nf, cells);
        let mut pairs = Pairs::default();
        pairs.build(&pos, nf, &fluid, &walls, kernel);
        let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| pos[a][i]) };
        let offset = |i: usize, j: usize| -> [f64; D] {
            let (p, q) = (point(i), point(j));
            std::array::from_fn(|a| {
                let d = p[a] - q[a];
                if periodic[a] {
                    d - d.round()
                } else {
                    d
                }
            })
        };
        let dist = |i: usize, j: usize| offset(i, j).iter().map(|d| d * d).sum::<f64>().sqrt();
        let mut total = 0;
        let mut wall_rows: Vec<Vec<(u32, f32)>> = vec![Vec::new(); nw];
        for i in 0..nf {
            // Each fluid pair in the row of its lower index, each wall pair
            // in the fluid particle's.
            let want: Vec<(usize, f64)> = (i + 1..nf + nw)
                .map(|j| (j, dist(i, j)))
                .filter(|&(_, r)| r < radius)
                .collect();
            // Layout: the fluid pairs in increasing index, then the walls.
            let (ch, o) = (&pairs.chunks[i / ROW_CHUNK], i % ROW_CHUNK);
            let (fluid, walls) = (ch.upper_row(o), ch.wall_pairs(o));
            assert!(fluid.0.windows(2).all(|w| w[0] < w[1]), "row {i}");
            assert!(walls.0.iter().all(|&j| j as usize >= nf), "row {i}");
            let entries = |(j, w, f): (&[u32], &[f32], &[f32])| {
                let (j, w, f) = (j.to_vec(), w.to_vec(), f.to_vec());
                (0..j.len()).map(move |k| (j[k] as usize, w[k], f[k]))
            };
            let mut got: Vec<(usize, f32, f32)> = entries(fluid).chain(entries(walls)).collect();
            got.sort_by_key(|g| g.0);
            assert_eq!(
                got.iter().map(|g| g.0).collect::<Vec<_>>(),
                want.iter().map(|w| w.0).collect::<Vec<_>>(),
                "row {i}"
            );
            for (&(j, w, f), &(_, r)) in got.iter().zip(&want) {
                // Stored in single precision: rounded to the nearest
                // float, within half its spacing (2^-24 relative).
                let (w0, f0) = kernel.w_and_grad(r);
                let half_ulp = 0.5 * f32::EPSILON as f64;
                assert!(
                    (w as f64 - w0).abs() <= half_ulp * w0.abs(),
                    "W of ({i}, {j})"
                );
                assert!(
                    (f as f64 - f0).abs() <= half_ulp * f0.abs(),
                    "F of ({i}, {j})"
                );
                if j >= nf {
                    wall_rows[j - nf].push((i as u32, w));
                }
            }
            // The stored gradients: `F (x_i - x_j)` (minimum image),
            // rounded once to single precision.
            for range in [ch.upper_range(o), ch.wall_range(o)] {
                ch.for_pairs::<D>(range, |j, _, _, grad| {
                    let (d, f0) = (offset(i, j), kernel.w_and_grad(dist(i, j)).1);
                    let norm = f0.abs() * d.iter().map(|x| x * x).sum::<f64>().sqrt();
                    for a in 0..D {
                        let want = f0 * d[a];
                        let tol = 0.5 * f32::EPSILON as f64 * want.abs() + 1e-12 * norm;
                        assert!((grad[a] - want).abs() <= tol, "grad W of ({i}, {j})");
                    }
                });
            }
            total += want.len();
        }
        assert_eq!(pairs.len(), total);
        let active: Vec<u32> = (0..nw)
            .filter(|&b| !wall_rows[b].is_empty())
            .map(|b| (nf + b) as u32)
            .collect();
        assert_eq!(pairs.active, active);
        for (k, &b) in pairs.active.iter().enumerate() {
            let (lo, hi) = (
                pairs.wall_start[k] as usize,
                pairs.wall_start[k + 1] as usize,
            );
            let want = &wall_rows[b as usize - nf];
            assert_eq!(
                &pairs.wall_j[lo..hi],
                want.iter().map(|x| x.0).collect::<Vec<_>>()
            );
            assert_eq!(
                &pairs.wall_w[lo..hi],
                want.iter().map(|x| x.1).collect::<Vec<_>>()
            );
        }
        check_isa_bit_identity(&pairs, (&pos, nf), (&fluid, &walls), kernel);
    }

    /// The rows `check_pairs` built, built again with the baseline
    /// instruction set: the same bit for bit (the unfused vector code does
    /// the baseline's operations in its order).
    fn check_isa_bit_identity<const D: usize>(
        pairs: &Pairs,
        (pos, nf): (&[Vec<f64>; D], usize),
        (fluid, walls): (&CellList<D>, &CellList<D>),
        kernel: FixedKernel,
    ) {
        let mut base = Pairs::default();
        base.build_with(Isa::Baseline, pos, nf, fluid, walls, kernel);
        assert_eq!(base.len(), pairs.len());
        for i in 0..nf {
            let (c, o) = (i / ROW_CHUNK, i % ROW_CHUNK);
            for part in [RowChunk::upper_row, RowChunk::wall_pairs] {
                let (bj, bw, bf) = part(&base.chunks[c], o);
                let (j, w, f) = part(&pairs.chunks[c], o);
                assert_eq!(bj, j, "row {i}");
                let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(bw), bits(w), "W of row {i}");
                assert_eq!(bits(bf), bits(f), "F of row {i}");
            }
        }
        for (b, c) in base.chunks.iter().zip(&pairs.chunks) {
            let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            for a in 0..D {
                assert_eq!(bits(&b.g[a]), bits(&c.g[a]), "gradients");
            }
        }
        assert_eq!(base.active, pairs.active);
        assert_eq!(base.wall_start, pairs.wall_start);
        assert_eq!(base.wall_j, pairs.wall_j);
        assert_eq!(base.wall_w, pairs.wall_w);
    }

    /// [`Pairs::build`] against brute force (`check_pairs`): uniform and
    /// clustered particles, 3D at reach 1 and 2, and 2D with a periodic
    /// axis (the minimum-image path).
    #[test]
    fn pairs_match_brute_force() {
        for clustered in [false, true] {
            check_pairs::<3>([false; 3], 1, clustered);
            check_pairs::<3>([false; 3], 2, clustered);
            check_pairs::<2>([true, false], 2, clustered);
        }
    }

    /// Water without viscosity under gravity, `nf` fluid particles of
    /// mass 0.2.
    fn inviscid_water(nf: usize, free_surface: bool) -> Physics<3> {
        Physics {
            m: 0.2,
            rho0: 1000.0,
            nu: 0.0,
            alpha: 0.0,
            c_av: 60.0,
            g: [0.0, -9.81, 0.0],
            free_surface,
            surface: SurfaceDensity::default(),
            residual: Residual::default(),
            min_neighbours: 1,
            n_fluid: nf,
        }
    }

    /// [`wall_kappa`] on the solve's [`wall_weights`] against the direct
    /// extrapolation ([`extrapolated_k`]), with and without the
    /// hydrostatic term and the clamp, and its increments into `kr` on a
    /// second call: random particles in a box of walls.
    #[test]
    fn wall_pressure_from_the_solve_weights_matches_adami() {
        let (nf, nw) = (600, 300);
        let kernel = FixedKernel::new(KernelKind::WendlandC2, 3, 0.06);
        let mut rng = SplitMix64::new(7);
        let (pos, fluid, pairs) = random_pairs((nf, nw), kernel, [false; 3], false, &mut rng);
        let g = Geometry::new(&pos, &pairs, &fluid, kernel);
        let k: Vec<f64> = (0..nf + nw).map(|_| rng.uniform(-2.0, 5.0)).collect();
        let k2: Vec<f64> = k.iter().map(|x| x + rng.uniform(-1.0, 1.0)).collect();
        assert!(pairs.n_active_walls() > 50);
        for (hydrostatic, free_surface) in [(true, false), (false, false), (true, true)] {
            let ph = inviscid_water(nf, free_surface);
            let mut weights = Vec::new();
            wall_weights(&g, &ph, hydrostatic, &mut weights);
            let (mut applied, mut kr) = (vec![0.0; nf + nw], vec![0.0; nf + nw]);
            wall_kappa(&g, &ph, (&k, &weights), true, &mut applied, &mut kr);
            let first = applied.clone();
            wall_kappa(&g, &ph, (&k2, &weights), false, &mut applied, &mut kr);
            for (n, &b) in pairs.active.iter().enumerate() {
                let b = b as usize;
                let (lo, hi) = (
                    pairs.wall_start[n] as usize,
                    pairs.wall_start[n + 1] as usize,
                );
                let row = (b, &pairs.wall_j[lo..hi], &pairs.wall_w[lo..hi]);
                let clamp = |x: f64| if free_surface { x.max(0.0) } else { x };
                let want = clamp(extrapolated_k(&g, &ph, row, |j| k[j], hydrostatic));
                let want2 = clamp(extrapolated_k(&g, &ph, row, |j| k2[j], hydrostatic));
                let tol = 1e-12 * (1.0 + want.abs() + want2.abs());
                assert!(
                    (first[b] - want).abs() <= tol,
                    "wall {b}: {} against {want}",
                    first[b]
                );
                assert!(
                    (applied[b] - want2).abs() <= tol,
                    "wall {b}: {} against {want2}",
                    applied[b]
                );
                let inc = (want2 - want) / ph.rho0;
                assert!(
                    (kr[b] - inc).abs() <= tol / ph.rho0,
                    "wall {b}: increment {}",
                    kr[b]
                );
            }
        }
    }

    /// [`non_pressure`] without viscosity is the body force alone, without
    /// a sweep, what the sweep gives as the viscosity vanishes (here `nu`
    /// the smallest normal float: terms below 1e-290): on
    /// random particles in a box of walls, moving at random.
    #[test]
    fn inviscid_non_pressure_is_the_body_force() {
        let (nf, nw) = (600, 300);
        let kernel = FixedKernel::new(KernelKind::WendlandC2, 3, 0.06);
        let mut rng = SplitMix64::new(5);
        let (pos, fluid, pairs) = random_pairs((nf, nw), kernel, [false; 3], false, &mut rng);
        let g = Geometry::new(&pos, &pairs, &fluid, kernel);
        let vel: [Vec<f64>; 3] = std::array::from_fn(|_| {
            (0..nf + nw)
                .map(|k| if k < nf { rng.uniform(-1.0, 1.0) } else { 0.0 })
                .collect()
        });
        let vw: [Vec<f64>; 3] = std::array::from_fn(|_| vec![0.0; nf + nw]);
        let rho = vec![1000.0; nf + nw];
        let inv_rho = vec![1e-3; nf + nw];
        let mut ph = inviscid_water(nf, true);
        let gravity = ph.g;
        assert!(!ph.viscous());
        let mut fast = vec![[1.0; 3]; nf];
        let mut sc = Scatter::default();
        let top = non_pressure(&g, &ph, &vel, &vw, (&rho, &inv_rho), (&mut fast, &mut sc));
        assert_eq!(top, 9.81);
        assert!(fast.iter().all(|a| *a == gravity));
        ph.nu = f64::MIN_POSITIVE;
        assert!(ph.viscous());
        let mut swept = vec![[1.0; 3]; nf];
        non_pressure(&g, &ph, &vel, &vw, (&rho, &inv_rho), (&mut swept, &mut sc));
        let off = swept
            .iter()
            .zip(&fast)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
            .fold(0.0, f64::max);
        assert!(
            off < 1e-290,
            "the sweep's limit is {off} off the body force"
        );
        // A viscosity that acts moves every particle with neighbours.
        ph.nu = 1e-3;
        non_pressure(&g, &ph, &vel, &vw, (&rho, &inv_rho), (&mut swept, &mut sc));
        let moved = swept.iter().filter(|a| **a != gravity).count();
        assert!(moved > nf * 9 / 10, "{moved} of {nf} felt the viscosity");
    }

    /// [`scatter_sweep`]'s half sweeps against the sums over every
    /// particle's neighbours (each stored pair seen from both ends, the
    /// walls' from the fluid's): a pair force `(q_i + q_j) F_ij (x_i - x_j)` (antisymmetric)
    /// with a per-row wall part, and a rate `F_ij (v_i - v_j) . (x_i -
    /// x_j)` (symmetric), on uniform and clustered particles, 3D and 2D
    /// with a periodic axis; the sums the same bit for bit on one thread
    /// and on three (fixed tasks).
    #[test]
    fn half_sweeps_match_full_rows() {
        fn check<const D: usize>(periodic: [bool; D], clustered: bool) {
            let (nf, nw) = (1500, 300);
            let kernel = FixedKernel::new(KernelKind::CubicSpline, D, 0.04);
            let mut rng = SplitMix64::new(17 + u64::from(clustered));
            let (pos, fluid, pairs) = random_pairs((nf, nw), kernel, periodic, clustered, &mut rng);
            let g = Geometry::new(&pos, &pairs, &fluid, kernel);
            let q: Vec<f64> = (0..nf + nw).map(|_| rng.uniform(-1.0, 1.0)).collect();
            let vel: [Vec<f64>; D] =
                std::array::from_fn(|_| (0..nf + nw).map(|_| rng.uniform(-1.0, 1.0)).collect());
            let q = &q[..];
            let force = |sc: &mut Scatter| {
                let walls = |i: usize| {
                    let mut a = [0.0; D];
                    g.for_walls(i, |j, d, _, f, _| {
                        for x in 0..D {
                            a[x] += (q[i] + q[j]) * f * d[x];
                        }
                    });
                    (q[i], a)
                };
                scatter_sweep(&g, sc, walls, move |&qi, j, d, _, f, _| {
                    let c: [f64; D] = std::array::from_fn(|x| (qi + q[j]) * f * d[x]);
                    (c, c.map(|v| -v))
                });
                (0..nf).map(|i| sc.total::<D>(i)).collect::<Vec<_>>()
            };
            let vs: [&[f64]; D] = std::array::from_fn(|k| &vel[k][..]);
            let rate = |sc: &mut Scatter| {
                let row = |i: usize| (std::array::from_fn::<f64, D, _>(|k| vs[k][i]), [0.0]);
                scatter_sweep(&g, sc, row, move |vi, j, d, _, f, _| {
                    let c = f * (0..D).map(|k| (vi[k] - vs[k][j]) * d[k]).sum::<f64>();
                    ([c], [c])
                });
                (0..nf).map(|i| sc.total::<1>(i)[0]).collect::<Vec<_>>()
            };
            let mut sc = Scatter::default();
            let (got_force, got_rate) = (force(&mut sc), rate(&mut sc));
            assert!(sc.tasks.len() > 1, "one task only: nothing crosses tasks");
            let (mut scale_f, mut scale_r, mut off_f, mut off_r) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
            // Every fluid particle's neighbours with their stored `F`.
            let mut full: Vec<Vec<(usize, f64)>> = vec![Vec::new(); nf];
            for i in 0..nf {
                let (ch, o) = (&pairs.chunks[i / ROW_CHUNK], i % ROW_CHUNK);
                for part in [RowChunk::upper_row, RowChunk::wall_pairs] {
                    let (cols, _, fs) = part(ch, o);
                    for (&j, &f) in cols.iter().zip(fs) {
                        full[i].push((j as usize, f as f64));
                        if (j as usize) < nf {
                            full[j as usize].push((i, f as f64));
                        }
                    }
                }
            }
            for i in 0..nf {
                let (mut a, mut r) = ([0.0; D], 0.0);
                let xi = g.point(i);
                for &(j, f) in &full[i] {
                    let d = fluid.delta(&xi, &g.point(j));
                    for x in 0..D {
                        a[x] += (q[i] + q[j]) * f * d[x];
                    }
                    if j < nf {
                        r += f * (0..D).map(|k| (vel[k][i] - vel[k][j]) * d[k]).sum::<f64>();
                    }
                }
                for x in 0..D {
                    scale_f = scale_f.max(a[x].abs());
                    off_f = off_f.max((got_force[i][x] - a[x]).abs());
                }
                scale_r = scale_r.max(r.abs());
                off_r = off_r.max((got_rate[i] - r).abs());
            }
            assert!(
                off_f <= 1e-12 * scale_f,
                "force off by {off_f} of {scale_f}"
            );
            assert!(off_r <= 1e-12 * scale_r, "rate off by {off_r} of {scale_r}");
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads);
                let both = || {
                    (
                        force(&mut Scatter::default()),
                        rate(&mut Scatter::default()),
                    )
                };
                pool.build().unwrap().install(both)
            };
            let (one, three) = (on(1), on(3));
            assert!(
                one == three && one == (got_force, got_rate),
                "sums depend on the threads"
            );
        }
        for clustered in [false, true] {
            check::<3>([false; 3], clustered);
            check::<2>([true, false], clustered);
        }
    }

    /// The kernel gradients `(j, grad W_ij)` of every particle of a
    /// periodic `n x n` lattice of unit spacing. Brute force over all pairs.
    fn periodic_pairs(kernel: &FixedKernel, n: usize) -> Vec<Vec<(usize, [f64; 2])>> {
        let pos: Vec<[f64; 2]> = (0..n * n)
            .map(|i| [(i % n) as f64, (i / n) as f64])
            .collect();
        let image = |a: f64| a - n as f64 * (a / n as f64).round();
        (0..n * n)
            .map(|i| {
                (0..n * n)
                    .filter_map(|j| {
                        let d = [image(pos[i][0] - pos[j][0]), image(pos[i][1] - pos[j][1])];
                        let r = (d[0] * d[0] + d[1] * d[1]).sqrt();
                        (j != i && r < kernel.radius()).then(|| {
                            let f = kernel.w_and_grad(r).1;
                            (j, [f * d[0], f * d[1]])
                        })
                    })
                    .collect()
            })
            .collect()
    }

    /// The Jacobi-scaled pressure operator applied to `k` on the lattice
    /// of `pairs`, as the solver composes it: the velocity `v_i = -sum_j
    /// (k_i + k_j) grad W_ij`, then the density rate `sum_j (v_i - v_j) .
    /// grad W_ij`, over the diagonal `|sum_j grad W_ij|^2 + sum_j |grad
    /// W_ij|^2`.
    fn scaled_operator(pairs: &[Vec<(usize, [f64; 2])>], k: &[f64], out: &mut [f64]) {
        let v: Vec<[f64; 2]> = pairs
            .iter()
            .enumerate()
            .map(|(i, row)| {
                let mut v = [0.0; 2];
                for &(j, g) in row {
                    for a in 0..2 {
                        v[a] -= (k[i] + k[j]) * g[a];
                    }
                }
                v
            })
            .collect();
        for (i, row) in pairs.iter().enumerate() {
            let (mut rate, mut sum, mut sq) = (0.0, [0.0; 2], 0.0);
            for &(j, g) in row {
                rate += (v[i][0] - v[j][0]) * g[0] + (v[i][1] - v[j][1]) * g[1];
                sum = [sum[0] + g[0], sum[1] + g[1]];
                sq += g[0] * g[0] + g[1] * g[1];
            }
            out[i] = rate / (sum[0] * sum[0] + sum[1] * sum[1] + sq);
        }
    }

    /// The plane-wave formula of `lattice_spectral_radius` against power
    /// iteration on the explicit operator of a periodic lattice (fixed
    /// start), for both kernels at three ratios h/dx; and the default
    /// bounds it gives.
    #[test]
    fn lattice_spectral_radius_matches_power_iteration() {
        let n = 24;
        for kind in [KernelKind::WendlandC2, KernelKind::CubicSpline] {
            for ratio in [1.3, 1.5, 2.0] {
                let kernel = FixedKernel::new(kind, 2, ratio);
                let formula = lattice_spectral_radius::<2>(&kernel, 1.0);
                let pairs = periodic_pairs(&kernel, n);
                let mut k: Vec<f64> = (0..n * n)
                    .map(|i| ((i * 7919) % 101) as f64 / 101.0 - 0.5)
                    .collect();
                let mut ak = vec![0.0; n * n];
                let mut lambda = 0.0;
                for _ in 0..300 {
                    scaled_operator(&pairs, &k, &mut ak);
                    let norm = ak.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let knorm = k.iter().map(|v| v * v).sum::<f64>().sqrt();
                    lambda = norm / knorm;
                    k.iter_mut().zip(&ak).for_each(|(k, a)| *k = a / norm);
                }
                eprintln!(
                    "{kind:?} h/dx = {ratio}: formula {formula:.4}, power iteration {lambda:.4}"
                );
                // The power iteration sees only the wavenumbers of the
                // 24-periodic lattice, the formula a 64-point grid.
                assert!(
                    (formula - lambda).abs() < 0.02 * formula,
                    "{kind:?} h/dx = {ratio}: formula {formula} against power iteration {lambda}"
                );
            }
        }
        let wendland = |dim, ratio| FixedKernel::new(KernelKind::WendlandC2, dim, ratio);
        let hi2 = spectral_bounds::<2>(&wendland(2, 1.5), 1.0).1;
        let hi3 = spectral_bounds::<3>(&wendland(3, 1.3), 1.0).1;
        assert!((hi2 - 5.0).abs() < 0.05, "2D bound {hi2}");
        assert!((hi3 - 6.3).abs() < 0.05, "3D bound {hi3}");
    }
}
