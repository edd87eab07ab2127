//! 2D remeshed vortex particle method (Koumoutsakos, Cottet & Rossinelli,
//! "Flow simulations using particles", sections 2.2.2, 2.3.2, Algorithm 1).
//!
//! State: particles `(x_p, y_p, Gamma_p)` (structure of arrays), volume
//! `h^2`, vorticity `omega_p = Gamma_p / h^2`. Each time step:
//!
//! 1. for each of the three stages of the low-storage Williamson RK3, the
//!    right-hand side `(dx/dt, dy/dt, dGamma/dt) = (u, v, 0)` is evaluated
//!    at the current positions (one evaluation per stage):
//!    * [`VelocityMethod::Vic`] (vortex-in-cell): P2M of `Gamma` with M4' to
//!      a grid, `omega = W / h^2`, Poisson solve `lap(psi) = -omega`
//!      (periodic spectral or free-space Hockney-Eastwood), velocity on the
//!      grid (4th-order differences of `psi`, spectral when periodic), M2P to
//!      the particles;
//!    * [`VelocityMethod::Direct`]: regularised Biot-Savart with Gaussian
//!      blobs of core `sigma` (O(N^2), free space only);
//! 2. remeshing (every step unless disabled): M4' P2M onto the lattice, and
//!    for `nu > 0` one explicit Heun step of `dW/dt = nu lap(W)` with the
//!    5-point Laplacian on the lattice ("diffusion on the remeshing grid";
//!    exactly conservative, lets the support grow), then new particles where
//!    `|W| > cutoff * max |W|`. This is a Lie splitting of advection and
//!    diffusion: exact when they commute (axisymmetric vortices,
//!    Taylor-Green), first order in `dt` otherwise (an `O(nu dt)` shift of
//!    the output times rather than an accumulating error).
//!    Without remeshing the viscous term is instead part of the particle
//!    right-hand side of every RK stage (Algorithm 1): the 5-point Laplacian
//!    of the grid vorticity interpolated back with M2P,
//!    `dGamma_p/dt = nu h^2 lap(omega)(x_p)` (not exactly conservative once
//!    particles leave the lattice).
//!
//! Time step: Lagrangian CFL `dt = C / max |grad u|` (independent of `h`),
//! and for `nu > 0` the explicit diffusion limit `dt <= h^2 / (4 nu)`: the
//! 5-point Laplacian's spectrum is `[-8 nu/h^2, 0]` and the stability
//! interval of Heun's method (used on the remeshing lattice) is `[-2, 0]`
//! (RK3's, used without remeshing, is `[-2.51, 0]`).
//! [`VortexSolver2::step`] refuses larger steps.
//!
//! Free-space grids are rebuilt every stage to cover the particles plus
//! `margin` cells, lattice aligned and with sticky FFT-friendly sizes
//! ([`GridSpec2::covering_sticky`]), so the cached Poisson plans are reused
//! while the vorticity moves and grows; the bounding box of the particles
//! comes from the pass that wrote their positions (RK update, particle
//! creation), so no separate min/max pass is made. Right after remeshing the
//! particles *are* the lattice, so the first RK stage of the next step takes
//! the grid vorticity from the remeshing nodal field instead of a P2M, and
//! the particle velocity is the nodal velocity read at each particle's node
//! ([`m2p_2d_at_nodes`]) instead of an M2P.
//!
//! A guard checks every step for non-finite values, circulation drift,
//! linear/angular impulse drift (free space), growth of max |omega| and of
//! enstrophy, and runaway grids or particle counts, and reports failures as
//! data ([`GuardFailure`]), never by panicking.
//!
//! Cost per step (VIC): 3 x (P2M 16 nodes/particle + 2 real 2D FFTs of the
//! padded `2nx x 2ny` grid in free space + differencing + M2P 16
//! nodes/particle/field) + one remeshing (P2M + 2 passes over the nodes);
//! after remeshing the first stage's P2M is a copy and its M2P one read per
//! field and particle. Measured with `examples/bench_vic.rs` (779k
//! particles, 1024^2 grid, padded FFTs 2048^2, 2 threads on a shared
//! machine; CPU time per thread, minimum of 4 runs): one step 119 ms for
//! FFTs of 3 x 22 ms, 1.8 x its FFTs (before the blocked P2M/M2P kernels,
//! the nodal first-stage read and the fused bounds: 159 ms, 2.25 x). Phases
//! of the quietest run (wall ms, summed over the 3 stages): P2M 19 (2
//! deposits + 1 copy), FFT 131, differencing 8, M2P 25 (2 gathers + 1 nodal
//! read), RK update 6, remesh 12, diagnostics 3, covering grids 0. Each
//! 2D P2M or M2P of 1e6 particles takes about 7 ms of CPU per thread and
//! is bound by memory traffic rather than arithmetic.

use crate::core::biot_savart::{
    biot_savart_2d, biot_savart_2d_with_gradient, max_gradient_norm, Blobs,
};
use crate::core::finite_difference::{
    curl_of_stream_function, diffuse_heun, laplacian, max_velocity_gradient, FdOrder,
};
use crate::core::fmm2d::{Fmm2d, FmmParams};
use crate::core::grid::{copy_lattice_window, min_max_finite, GridSpec2};
use crate::core::interpolation::{m2p_2d, m2p_2d_at_nodes, Boundary, P2m};
use crate::core::poisson::{FreeSpacePoissonCache, PeriodicPoisson2};
use crate::core::remesh::{particles_from_nodes, ParticleBuffers2, RemeshStats, Remesher2};
use crate::core::treecode2d::Treecode2d;
use rayon::prelude::*;
use std::fmt;
use std::time::Instant;

/// Particles per parallel work unit of the particle updates.
const PARTICLE_BLOCK: usize = 4096;

/// The overlap guard looks at grid nodes whose deposited circulation is at
/// least this fraction of the largest (inside the vorticity, away from the
/// edge of the particle cloud, where the coverage falls to 0 by design).
const OVERLAP_REGION: f64 = 0.1;

/// Low-storage (2N) third-order Runge-Kutta of Williamson (1980):
/// `q = a_s q + dt f(x); x = x + b_s q`.
const RK3_A: [f64; 3] = [0.0, -5.0 / 9.0, -153.0 / 128.0];
const RK3_B: [f64; 3] = [1.0 / 3.0, 15.0 / 16.0, 8.0 / 15.0];

/// Computational domain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Domain {
    /// Unbounded plane; grids follow the particles.
    FreeSpace,
    /// Periodic box `[x0, x0 + lx) x [y0, y0 + ly)`; `lx/h`, `ly/h` integers.
    Periodic {
        /// Lower-left corner, x.
        x0: f64,
        /// Lower-left corner, y.
        y0: f64,
        /// Box length in x.
        lx: f64,
        /// Box length in y.
        ly: f64,
    },
}

/// How the velocity is computed from the particles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VelocityMethod {
    /// Vortex-in-cell: P2M, FFT Poisson solve, differencing, M2P.
    Vic,
    /// Direct regularised Biot-Savart sum with Gaussian core `sigma`
    /// (free space only); use `sigma >= h` for overlap.
    Direct {
        /// Gaussian core width (standard deviation).
        sigma: f64,
    },
    /// The same regularised sum by the fast multipole method (or a
    /// Barnes-Hut treecode) at a relative `tolerance` (free space only).
    Fast {
        /// Gaussian core width (standard deviation).
        sigma: f64,
        /// Relative error promised by the expansions.
        tolerance: f64,
        /// Largest number of particles in a leaf box.
        leaf_size: usize,
        /// Treecode instead of FMM.
        treecode: bool,
    },
}

/// Thresholds of the failure guard.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GuardLimits {
    /// Free space only: max drift of the linear impulse, relative to
    /// `sum |Gamma_p| * R` with `R^2 = sum |Gamma_p| r_p^2 / sum |Gamma_p|`
    /// (at t = 0), and of the angular impulse from its exact evolution
    /// `A(0) + 4 nu Gamma t`, relative to `sum |Gamma_p| r_p^2`. Both are
    /// invariants of the continuous problem, and a particle set thrown
    /// outwards by an unstable step violates them at once.
    pub max_impulse_drift: f64,
    /// Max `|Gamma(t) - Gamma(0)| / sum |Gamma_p(0)|`.
    pub max_circulation_drift: f64,
    /// Max `max|omega(t)| / max|omega(0)|`.
    pub max_vorticity_growth: f64,
    /// Max `Z(t) / Z(0)` with `Z` the enstrophy (non-increasing for Euler
    /// and Navier-Stokes in 2D, so growth means instability).
    pub max_enstrophy_growth: f64,
    /// Without remeshing only: max departure from 1 of the particle coverage
    /// `c(x) = sum_p W((x - x_p) / h)` (M4', 1 on a lattice) on the grid
    /// nodes where the vorticity lives (`|omega| >= 0.1 max|omega|`). When
    /// the flow strains the particles apart their blobs stop overlapping
    /// (the notes, section 2.3.2), holes (`c << 1`) and clumps (`c >> 1`)
    /// appear, and the vorticity they carry no longer converges.
    pub max_overlap_error: f64,
    /// Largest grid (nodes) a velocity evaluation may build.
    pub max_grid_nodes: usize,
    /// Largest number of particles.
    pub max_particles: usize,
}

impl Default for GuardLimits {
    fn default() -> Self {
        Self {
            max_impulse_drift: 0.05,
            max_circulation_drift: 1e-6,
            max_vorticity_growth: 1.5,
            max_enstrophy_growth: 1.2,
            max_overlap_error: 0.5,
            max_grid_nodes: 1 << 24,
            max_particles: 1 << 25,
        }
    }
}

/// Solver configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VortexConfig {
    /// Lattice spacing (particle spacing after remeshing).
    pub h: f64,
    /// Kinematic viscosity.
    pub nu: f64,
    /// Free space or periodic box.
    pub domain: Domain,
    /// VIC or direct Biot-Savart.
    pub method: VelocityMethod,
    /// Remesh after every step (recommended; off only to show the loss of
    /// overlap).
    pub remesh: bool,
    /// Relative cut-off of remeshing: nodes with `|W| <= cutoff max|W|` get no
    /// particle.
    pub cutoff: f64,
    /// Lagrangian CFL number `C` of [`VortexSolver2::stable_dt`].
    pub lcfl: f64,
    /// Free-space grids: cells between the particles and the grid edge
    /// (>= 4: M4' support 2 plus the 4th-order difference stencil).
    pub margin: usize,
    /// Order of the differences giving the velocity from psi (free space).
    pub fd_order: FdOrder,
    /// Failure thresholds.
    pub guard: GuardLimits,
}

impl VortexConfig {
    /// Free-space VIC defaults: remesh every step, cut-off 1e-8, LCFL 0.5.
    pub fn free_space(h: f64, nu: f64) -> Self {
        Self {
            h,
            nu,
            domain: Domain::FreeSpace,
            method: VelocityMethod::Vic,
            remesh: true,
            cutoff: 1e-8,
            lcfl: 0.5,
            margin: 4,
            fd_order: FdOrder::Fourth,
            guard: GuardLimits::default(),
        }
    }

    /// Periodic-box VIC defaults with `n = lx / h` nodes per unit length.
    pub fn periodic(x0: f64, y0: f64, lx: f64, ly: f64, h: f64, nu: f64) -> Self {
        Self {
            domain: Domain::Periodic { x0, y0, lx, ly },
            ..Self::free_space(h, nu)
        }
    }

    /// Explicit diffusion limit `h^2 / (4 nu)` (infinite for `nu = 0`).
    pub fn diffusion_dt_limit(&self) -> f64 {
        if self.nu > 0.0 {
            self.h * self.h / (4.0 * self.nu)
        } else {
            f64::INFINITY
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        if !(self.h > 0.0 && self.h.is_finite()) {
            return Err(ConfigError::BadSpacing(self.h));
        }
        if !(self.nu >= 0.0 && self.nu.is_finite()) {
            return Err(ConfigError::BadViscosity(self.nu));
        }
        if !(self.lcfl > 0.0 && self.lcfl.is_finite()) {
            return Err(ConfigError::BadLcfl(self.lcfl));
        }
        if !(self.cutoff >= 0.0 && self.cutoff < 1.0) {
            return Err(ConfigError::BadCutoff(self.cutoff));
        }
        if self.margin < 4 {
            return Err(ConfigError::MarginTooSmall(self.margin));
        }
        if let Domain::Periodic { lx, ly, .. } = self.domain {
            for l in [lx, ly] {
                let n = l / self.h;
                if !(n.is_finite() && (n - n.round()).abs() < 1e-9 * n.max(1.0) && n.round() >= 4.0)
                {
                    return Err(ConfigError::PeriodicBoxNotMultipleOfH {
                        length: l,
                        h: self.h,
                    });
                }
            }
            if matches!(
                self.method,
                VelocityMethod::Direct { .. } | VelocityMethod::Fast { .. }
            ) {
                return Err(ConfigError::DirectNeedsFreeSpace);
            }
        }
        if let VelocityMethod::Direct { sigma } | VelocityMethod::Fast { sigma, .. } = self.method {
            if !(sigma > 0.0 && sigma.is_finite()) {
                return Err(ConfigError::BadSigma(sigma));
            }
        }
        Ok(())
    }

    fn periodic_grid(&self) -> Option<GridSpec2> {
        match self.domain {
            Domain::Periodic { x0, y0, lx, ly } => {
                let nx = (lx / self.h).round() as usize;
                let ny = (ly / self.h).round() as usize;
                Some(GridSpec2::new(x0, y0, self.h, nx, ny))
            }
            Domain::FreeSpace => None,
        }
    }

    fn boundary(&self) -> Boundary {
        match self.domain {
            Domain::FreeSpace => Boundary::Free,
            Domain::Periodic { .. } => Boundary::Periodic,
        }
    }
}

/// Invalid configuration.
#[derive(Clone, Debug, PartialEq)]
pub enum ConfigError {
    /// `h` not positive and finite.
    BadSpacing(f64),
    /// `nu` negative or not finite.
    BadViscosity(f64),
    /// Lagrangian CFL number not positive and finite.
    BadLcfl(f64),
    /// Remeshing cut-off outside `[0, 1)`.
    BadCutoff(f64),
    /// Blob core size not positive and finite.
    BadSigma(f64),
    /// Grid margin below 4 cells.
    MarginTooSmall(usize),
    /// A periodic box length is not an integer multiple (>= 4) of `h`.
    PeriodicBoxNotMultipleOfH {
        /// The offending box length.
        length: f64,
        /// The lattice spacing.
        h: f64,
    },
    /// Direct Biot-Savart has no periodic images.
    DirectNeedsFreeSpace,
    /// Particle arrays of different lengths.
    ParticleArrays {
        /// Length of `x`.
        x: usize,
        /// Length of `y`.
        y: usize,
        /// Length of `gamma`.
        gamma: usize,
    },
    /// Sampling bounds must be finite with min < max.
    BadBounds([f64; 4]),
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadSpacing(h) => {
                write!(f, "lattice spacing must be positive and finite, got {h}")
            }
            Self::BadViscosity(nu) => write!(f, "viscosity must be >= 0, got {nu}"),
            Self::BadLcfl(c) => write!(f, "Lagrangian CFL number must be positive, got {c}"),
            Self::BadCutoff(c) => write!(f, "remeshing cut-off must be in [0, 1), got {c}"),
            Self::BadSigma(s) => write!(f, "blob core size must be positive, got {s}"),
            Self::MarginTooSmall(m) => write!(f, "grid margin must be >= 4 cells, got {m}"),
            Self::PeriodicBoxNotMultipleOfH { length, h } => {
                write!(
                    f,
                    "periodic box length {length} is not a multiple (>= 4) of h = {h}"
                )
            }
            Self::DirectNeedsFreeSpace => {
                write!(f, "direct Biot-Savart is only available in free space")
            }
            Self::ParticleArrays { x, y, gamma } => {
                write!(
                    f,
                    "particle arrays differ in length: x {x}, y {y}, gamma {gamma}"
                )
            }
            Self::BadBounds(b) => write!(f, "bad sampling bounds {b:?}"),
        }
    }
}

impl std::error::Error for ConfigError {}

/// Why a step was refused or the run declared failed.
#[derive(Clone, Debug, PartialEq)]
pub enum GuardFailure {
    /// A position, circulation or rate became NaN/inf.
    NonFinite {
        /// Step count when detected.
        step: u64,
        /// What was non-finite.
        quantity: &'static str,
    },
    /// Total circulation drifted beyond the limit.
    CirculationDrift {
        /// Step count when detected.
        step: u64,
        /// Circulation at t = 0.
        initial: f64,
        /// Circulation now.
        current: f64,
        /// `|current - initial| / sum |Gamma_p(0)|`.
        relative: f64,
        /// The configured limit.
        limit: f64,
    },
    /// max |omega| grew beyond the limit.
    VorticityGrowth {
        /// Step count when detected.
        step: u64,
        /// max |omega| at t = 0.
        initial_max: f64,
        /// max |omega| now.
        current_max: f64,
        /// `current_max / initial_max`.
        ratio: f64,
        /// The configured limit.
        limit: f64,
    },
    /// Enstrophy grew beyond the limit.
    EnstrophyGrowth {
        /// Step count when detected.
        step: u64,
        /// Enstrophy at t = 0.
        initial: f64,
        /// Enstrophy now.
        current: f64,
        /// `current / initial`.
        ratio: f64,
        /// The configured limit.
        limit: f64,
    },
    /// Without remeshing, the particles no longer overlap (see
    /// [`GuardLimits::max_overlap_error`]).
    OverlapLost {
        /// Step count when detected.
        step: u64,
        /// `max |c - 1|` where the vorticity lives.
        error: f64,
        /// The configured limit.
        limit: f64,
    },
    /// Linear or angular impulse (free space) left its exact evolution.
    ImpulseDrift {
        /// Step count when detected.
        step: u64,
        /// `"linear"` or `"angular"`.
        quantity: &'static str,
        /// Drift relative to the scale documented in [`GuardLimits`].
        relative: f64,
        /// The configured limit.
        limit: f64,
    },
    /// The free-space grid needed to cover the particles is too large
    /// (particles flung away by an unstable step).
    GridTooLarge {
        /// Step count when detected.
        step: u64,
        /// Nodes the grid would need.
        nodes: usize,
        /// The configured limit.
        limit: usize,
    },
    /// Remeshing created more particles than allowed.
    TooManyParticles {
        /// Step count when detected.
        step: u64,
        /// Particles after remeshing.
        particles: usize,
        /// The configured limit.
        limit: usize,
    },
    /// Particles left the grid (cannot happen with a covering grid unless
    /// positions are corrupt).
    ParticlesOutsideGrid {
        /// Step count when detected.
        step: u64,
        /// Particles not deposited entirely.
        count: usize,
    },
    /// `dt` violates the explicit diffusion limit (step refused, state kept).
    DiffusionLimitExceeded {
        /// Requested step.
        dt: f64,
        /// `h^2 / (4 nu)`.
        limit: f64,
    },
    /// `dt` not positive and finite (step refused, state kept).
    InvalidTimeStep {
        /// Requested step.
        dt: f64,
    },
}

impl fmt::Display for GuardFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite { step, quantity } => write!(f, "step {step}: non-finite {quantity}"),
            Self::CirculationDrift { step, initial, current, relative, limit } => write!(
                f,
                "step {step}: circulation drifted from {initial:e} to {current:e} (relative {relative:e} > {limit:e})"
            ),
            Self::VorticityGrowth { step, initial_max, current_max, ratio, limit } => write!(
                f,
                "step {step}: max|omega| grew from {initial_max:e} to {current_max:e} (x{ratio:.3} > x{limit})"
            ),
            Self::EnstrophyGrowth { step, initial, current, ratio, limit } => write!(
                f,
                "step {step}: enstrophy grew from {initial:e} to {current:e} (x{ratio:.3} > x{limit})"
            ),
            Self::ImpulseDrift { step, quantity, relative, limit } => {
                write!(f, "step {step}: {quantity} impulse drifted by {relative:e} (relative) > {limit:e}")
            }
            Self::OverlapLost { step, error, limit } => write!(
                f,
                "step {step}: the particles lost their overlap: their coverage sum_p W(x - x_p) departs from 1 by {error:.3} (> {limit}) where the vorticity lives; remesh them (method.remesh = true)"
            ),
            Self::GridTooLarge { step, nodes, limit } => {
                write!(f, "step {step}: grid of {nodes} nodes exceeds the limit {limit}")
            }
            Self::TooManyParticles { step, particles, limit } => {
                write!(f, "step {step}: {particles} particles exceed the limit {limit}")
            }
            Self::ParticlesOutsideGrid { step, count } => write!(f, "step {step}: {count} particles outside the grid"),
            Self::DiffusionLimitExceeded { dt, limit } => {
                write!(f, "dt = {dt:e} exceeds the explicit diffusion limit h^2/(4 nu) = {limit:e}")
            }
            Self::InvalidTimeStep { dt } => write!(f, "invalid time step {dt}"),
        }
    }
}

impl std::error::Error for GuardFailure {}

/// Integral diagnostics of the particle set (Koumoutsakos et al., section
/// 2.2.2): for inviscid free-space flow circulation, linear and angular
/// impulse are invariants; with viscosity `d(angular impulse)/dt = 4 nu Gamma`.
/// In a periodic box only circulation is an invariant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Diagnostics {
    /// Simulated time.
    pub time: f64,
    /// Steps taken.
    pub step: u64,
    /// Number of particles.
    pub particles: usize,
    /// `sum Gamma_p`.
    pub circulation: f64,
    /// `sum |Gamma_p|` (scale for relative circulation errors).
    pub abs_circulation: f64,
    /// `(sum y_p Gamma_p, -sum x_p Gamma_p)` (`int x cross omega`).
    pub linear_impulse: [f64; 2],
    /// `sum |x_p|^2 Gamma_p`.
    pub angular_impulse: f64,
    /// `sum |x_p|^2 |Gamma_p|` (scale for impulse errors).
    pub abs_angular_impulse: f64,
    /// `sum Gamma_p^2 / h^2` (`int omega^2`).
    pub enstrophy: f64,
    /// `max |Gamma_p| / h^2`.
    pub max_vorticity: f64,
    /// `1/2 int psi omega` on the grid (kinetic energy in a periodic box;
    /// the finite, conserved pseudo-energy in free space), if computed.
    pub energy: Option<f64>,
    /// Without remeshing: `max |c - 1|` of the particle coverage where the
    /// vorticity lives (see [`GuardLimits::max_overlap_error`]), measured
    /// after each step; `None` with remeshing (0 by construction).
    pub overlap_error: Option<f64>,
    /// All particle data finite.
    pub finite: bool,
}

/// Stable time step and its ingredients.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StableDt {
    /// `min(lcfl_dt, diffusion_dt)`; infinite when there is no flow.
    pub dt: f64,
    /// `C / max |grad u|`.
    pub lcfl_dt: f64,
    /// `h^2 / (4 nu)`.
    pub diffusion_dt: f64,
    /// `max |grad u|_F` at the current positions.
    pub max_velocity_gradient: f64,
}

/// Wall-clock seconds spent in the parts of a step (summed over its RK
/// stages, including the stage-1 evaluation done by `stable_dt`), for
/// profiling.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseTimings {
    /// Right-hand-side evaluations.
    pub evaluations: u32,
    /// Covering-grid construction (parallel min/max).
    pub grid: f64,
    /// P2M of the circulation (strip sort + scatter + reduce) and scaling.
    pub p2m: f64,
    /// FFT Poisson solves (spectral velocity included when periodic).
    pub poisson: f64,
    /// Velocity differencing, LCFL gradient and Laplacian on the grid.
    pub differencing: f64,
    /// M2P of the grid fields to the particles.
    pub m2p: f64,
    /// Direct Biot-Savart sums.
    pub direct: f64,
    /// RK3 register/state updates.
    pub update: f64,
    /// Remeshing (P2M, grid diffusion, particle creation).
    pub remesh: f64,
    /// Diagnostics and guard.
    pub diagnostics: f64,
}

/// What a successful step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReport {
    /// Step size used.
    pub dt: f64,
    /// `dt * max |grad u|` at the start of the step.
    pub lcfl_number: f64,
    /// `nu dt / h^2` (<= 1/4 enforced).
    pub diffusion_number: f64,
    /// Remeshing statistics (None when remeshing is off).
    pub remesh: Option<RemeshStats>,
    /// Diagnostics after the step.
    pub diagnostics: Diagnostics,
    /// Time spent per phase, since the previous step report.
    pub timings: PhaseTimings,
}

/// Grid machinery shared by the velocity and diffusion evaluations.
struct RhsEngine {
    p2m: P2m,
    grid: Option<GridSpec2>,
    omega: Vec<f64>,
    psi: Vec<f64>,
    ug: Vec<f64>,
    vg: Vec<f64>,
    lap: Vec<f64>,
    periodic: Option<PeriodicPoisson2>,
    free: FreeSpacePoissonCache,
    /// Per-particle velocity gradient (direct method).
    grad: [Vec<f64>; 4],
    /// Fast summation plans (built on first use, reused between calls).
    fmm: Option<Fmm2d>,
    treecode: Option<Treecode2d>,
    /// Tree depth, leaves and expansion order of the last fast summation.
    fast_stats: Option<FastStats>,
    timings: PhaseTimings,
}

/// What the last fast summation (FMM or treecode) did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FastStats {
    /// Deepest tree level (root = 0).
    pub depth: usize,
    /// Leaf boxes.
    pub leaves: usize,
    /// Expansion order (terms).
    pub order: usize,
    /// Near-field pairs summed directly.
    pub near_pairs: usize,
}

impl RhsEngine {
    fn new(cfg: &VortexConfig) -> Self {
        let periodic = cfg
            .periodic_grid()
            .map(|g| PeriodicPoisson2::new(g.nx, g.ny, g.h));
        Self {
            p2m: P2m::new(),
            grid: None,
            omega: Vec::new(),
            psi: Vec::new(),
            ug: Vec::new(),
            vg: Vec::new(),
            lap: Vec::new(),
            periodic,
            free: FreeSpacePoissonCache::new(4),
            grad: Default::default(),
            fmm: None,
            treecode: None,
            fast_stats: None,
            timings: PhaseTimings::default(),
        }
    }

    /// P2M of the particle circulation to a grid covering the particles
    /// (free) or the box (periodic), leaving `omega = W / h^2` in `self.omega`.
    ///
    /// `lattice`: the remeshing lattice and its nodal circulation when the
    /// particles are exactly the emitted lattice particles; their P2M is
    /// that field, so it is copied instead of deposited again.
    #[allow(clippy::too_many_arguments)]
    fn deposit_vorticity(
        &mut self,
        cfg: &VortexConfig,
        step: u64,
        x: &[f64],
        y: &[f64],
        gamma: &[f64],
        lattice: Option<(&GridSpec2, &[f64])>,
        bounds: Option<Bounds>,
    ) -> Result<GridSpec2, GuardFailure> {
        let t0 = Instant::now();
        let grid = match cfg.periodic_grid() {
            Some(g) => g,
            None => {
                let prev = self.grid.map(|g| (g.nx, g.ny));
                match bounds {
                    Some(b) => GridSpec2::covering_sticky_box(b, cfg.h, cfg.margin, prev),
                    None => GridSpec2::covering_sticky(x, y, cfg.h, cfg.margin, prev),
                }
                .ok_or(GuardFailure::NonFinite {
                    step,
                    quantity: "particle position",
                })?
            }
        };
        if grid.len() > cfg.guard.max_grid_nodes {
            return Err(GuardFailure::GridTooLarge {
                step,
                nodes: grid.len(),
                limit: cfg.guard.max_grid_nodes,
            });
        }
        let t1 = Instant::now();
        self.omega.resize(grid.len(), 0.0);
        let inv_vol = 1.0 / (cfg.h * cfg.h);
        if let Some((lg, nodal)) = lattice {
            copy_lattice_window(lg, nodal, &grid, &mut self.omega, inv_vol);
            self.grid = Some(grid);
            self.timings.grid += (t1 - t0).as_secs_f64();
            self.timings.p2m += t1.elapsed().as_secs_f64();
            return Ok(grid);
        }
        let bad =
            self.p2m
                .p2m_2d_scaled(&grid, cfg.boundary(), x, y, gamma, inv_vol, &mut self.omega);
        if bad > 0 {
            return Err(GuardFailure::ParticlesOutsideGrid { step, count: bad });
        }
        self.grid = Some(grid);
        self.timings.grid += (t1 - t0).as_secs_f64();
        self.timings.p2m += t1.elapsed().as_secs_f64();
        Ok(grid)
    }

    /// Right-hand side at positions `(x, y)`: `u`, `v`, `dg = nu h^2 lap(omega)`.
    /// Returns `max |grad u|` if `want_grad` (else NaN).
    #[allow(clippy::too_many_arguments)]
    fn eval(
        &mut self,
        cfg: &VortexConfig,
        step: u64,
        x: &[f64],
        y: &[f64],
        gamma: &[f64],
        u: &mut [f64],
        v: &mut [f64],
        dg: &mut [f64],
        want_grad: bool,
        lattice: Option<(&GridSpec2, &[f64])>,
        bounds: Option<Bounds>,
    ) -> Result<f64, GuardFailure> {
        if x.is_empty() {
            return Ok(0.0);
        }
        self.timings.evaluations += 1;
        // With remeshing, diffusion happens on the remeshing lattice.
        let viscous = cfg.nu > 0.0 && !cfg.remesh;
        let needs_grid = matches!(cfg.method, VelocityMethod::Vic) || viscous;
        let bc = cfg.boundary();
        let mut max_grad = f64::NAN;
        let grid = if needs_grid {
            Some(self.deposit_vorticity(cfg, step, x, y, gamma, lattice, bounds)?)
        } else {
            None
        };
        if let Some(g) = grid {
            if viscous {
                let t = Instant::now();
                self.lap.resize(g.len(), 0.0);
                laplacian(&self.omega, g.nx, g.ny, g.h, bc, &mut self.lap);
                self.timings.differencing += t.elapsed().as_secs_f64();
            }
        }
        match cfg.method {
            VelocityMethod::Vic => {
                let g = grid.expect("VIC always has a grid");
                let n = g.len();
                self.ug.resize(n, 0.0);
                self.vg.resize(n, 0.0);
                self.psi.resize(n, 0.0);
                let t0 = Instant::now();
                match self.periodic.as_mut() {
                    // Spectral velocity: the whole solve counts as Poisson.
                    Some(p) => p.solve_velocity(&self.omega, &mut self.ug, &mut self.vg, None),
                    None => self
                        .free
                        .get(g.nx, g.ny, g.h)
                        .solve_psi(&self.omega, &mut self.psi),
                }
                let t1 = Instant::now();
                if self.periodic.is_none() {
                    curl_of_stream_function(
                        &self.psi,
                        g.nx,
                        g.ny,
                        g.h,
                        Boundary::Free,
                        cfg.fd_order,
                        &mut self.ug,
                        &mut self.vg,
                    );
                }
                if want_grad {
                    max_grad = max_velocity_gradient(&self.ug, &self.vg, g.nx, g.ny, g.h, bc);
                }
                let t2 = Instant::now();
                // Lattice particles (first stage after remeshing) sit on
                // nodes of `g`: their M2P is a read of the nodal values.
                let on_nodes = lattice.is_some();
                match (viscous, on_nodes) {
                    (true, false) => m2p_2d(
                        &g,
                        bc,
                        [&self.ug, &self.vg, &self.lap],
                        x,
                        y,
                        [u, v, &mut *dg],
                    ),
                    (true, true) => m2p_2d_at_nodes(
                        &g,
                        bc,
                        [&self.ug, &self.vg, &self.lap],
                        x,
                        y,
                        [u, v, &mut *dg],
                    ),
                    (false, false) => m2p_2d(&g, bc, [&self.ug, &self.vg], x, y, [u, v]),
                    (false, true) => m2p_2d_at_nodes(&g, bc, [&self.ug, &self.vg], x, y, [u, v]),
                }
                self.timings.poisson += (t1 - t0).as_secs_f64();
                self.timings.differencing += (t2 - t1).as_secs_f64();
                self.timings.m2p += t2.elapsed().as_secs_f64();
            }
            VelocityMethod::Fast {
                sigma,
                tolerance,
                leaf_size,
                treecode,
            } => {
                let t = Instant::now();
                let params = FmmParams {
                    tolerance,
                    leaf_size,
                    sigma,
                };
                let result = if treecode {
                    self.treecode
                        .get_or_insert_with(|| Treecode2d::new(params))
                        .evaluate(x, y, gamma, u, v)
                } else {
                    self.fmm
                        .get_or_insert_with(|| Fmm2d::new(params))
                        .evaluate(x, y, gamma, u, v)
                };
                let stats = result.map_err(|_| GuardFailure::NonFinite {
                    step,
                    quantity: "particle position or circulation",
                })?;
                self.fast_stats = Some(FastStats {
                    depth: stats.depth,
                    leaves: stats.leaves,
                    order: stats.order,
                    near_pairs: stats.near_pairs,
                });
                if want_grad {
                    // The expansions give no gradient: take |grad u| as the
                    // largest particle vorticity max|Gamma| / h^2, twice the
                    // rotation rate of a vortex core (conservative there).
                    let gmax = gamma.par_iter().map(|g| g.abs()).reduce(|| 0.0, f64::max);
                    max_grad = gmax / (cfg.h * cfg.h);
                }
                self.timings.direct += t.elapsed().as_secs_f64();
                if viscous {
                    let t = Instant::now();
                    let g = grid.expect("viscous runs have a grid");
                    m2p_2d(&g, bc, [&self.lap], x, y, [&mut *dg]);
                    self.timings.m2p += t.elapsed().as_secs_f64();
                }
            }
            VelocityMethod::Direct { sigma } => {
                let t = Instant::now();
                let src = Blobs { x, y, gamma, sigma };
                if want_grad {
                    for gcomp in self.grad.iter_mut() {
                        gcomp.resize(x.len(), 0.0);
                    }
                    let [g0, g1, g2, g3] = &mut self.grad;
                    biot_savart_2d_with_gradient(&src, x, y, [u, v], [g0, g1, g2, g3]);
                    max_grad = max_gradient_norm([
                        &self.grad[0],
                        &self.grad[1],
                        &self.grad[2],
                        &self.grad[3],
                    ]);
                } else {
                    biot_savart_2d(&src, x, y, u, v);
                }
                self.timings.direct += t.elapsed().as_secs_f64();
                if viscous {
                    let t = Instant::now();
                    let g = grid.expect("viscous runs have a grid");
                    m2p_2d(&g, bc, [&self.lap], x, y, [&mut *dg]);
                    self.timings.m2p += t.elapsed().as_secs_f64();
                }
            }
        }
        if viscous {
            let c = cfg.nu * cfg.h * cfg.h;
            dg.par_chunks_mut(8192)
                .for_each(|s| s.iter_mut().for_each(|d| *d *= c));
        }
        // Inviscid stages leave `dg` untouched: the caller zeroes it once and
        // skips the circulation update (see `rk3_step`).
        Ok(max_grad)
    }
}

/// Bounding box `[xmin, xmax, ymin, ymax]` of particle positions, NaN when
/// some position is not finite (then no grid covers them).
type Bounds = [f64; 4];

/// Bounds of no particle (the identity of [`merge_bounds`]).
const NO_BOUNDS: Bounds = [
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::INFINITY,
    f64::NEG_INFINITY,
];

fn merge_bounds(a: Bounds, b: Bounds) -> Bounds {
    // NaN (non-finite positions) must survive the merge.
    let lo = |p: f64, q: f64| {
        if p.is_nan() || q.is_nan() {
            f64::NAN
        } else {
            p.min(q)
        }
    };
    let hi = |p: f64, q: f64| {
        if p.is_nan() || q.is_nan() {
            f64::NAN
        } else {
            p.max(q)
        }
    };
    [
        lo(a[0], b[0]),
        hi(a[1], b[1]),
        lo(a[2], b[2]),
        hi(a[3], b[3]),
    ]
}

/// Bounds of one block of positions (just written, so in cache).
fn block_bounds(x: &[f64], y: &[f64]) -> Bounds {
    let (x0, x1, fx) = min_max_finite(x);
    let (y0, y1, fy) = min_max_finite(y);
    if fx && fy {
        [x0, x1, y0, y1]
    } else {
        [f64::NAN; 4]
    }
}

/// One step of the low-storage Williamson RK3 on `state = (x, y, Gamma)`
/// with registers `q` and rates `f`: for stage `s`,
/// `q = A_s q + dt f(state); state += B_s q`. `rhs(state, f, bounds)`
/// evaluates the rates; `bounds` is the bounding box of the positions, found
/// by the update that wrote them (None for the initial state). If
/// `first_ready`, `f` already holds the rates at the initial state
/// (computed for the time-step estimate) and stage 1 reuses them. With
/// `update_gamma == false` the circulation rate is known to vanish and
/// `Gamma`, `q_Gamma` are not touched (a third less memory traffic).
/// Returns the bounds of the final positions.
#[allow(clippy::too_many_arguments)]
fn rk3_step<E>(
    dt: f64,
    state: [&mut Vec<f64>; 3],
    q: [&mut Vec<f64>; 3],
    f: [&mut Vec<f64>; 3],
    first_ready: bool,
    update_gamma: bool,
    mut rhs: impl FnMut([&[f64]; 3], [&mut [f64]; 3], Option<Bounds>) -> Result<(), E>,
) -> Result<Bounds, E> {
    let [sx, sy, sg] = state;
    let [qx, qy, qg] = q;
    let [fx, fy, fg] = f;
    let mut bounds = None;
    for stage in 0..3 {
        if stage > 0 || !first_ready {
            rhs(
                [&sx[..], &sy[..], &sg[..]],
                [&mut fx[..], &mut fy[..], &mut fg[..]],
                bounds,
            )?;
        }
        let (a, b) = (RK3_A[stage], RK3_B[stage]);
        let (fx, fy, fg) = (&**fx, &**fy, &**fg);
        let axpy = |start: usize, x: &mut [f64], q: &mut [f64], f: &[f64]| {
            for k in 0..x.len() {
                q[k] = a * q[k] + dt * f[start + k];
                x[k] += b * q[k];
            }
        };
        // One pass per stage: the update, and the bounds of the new
        // positions (for the next covering grid) while they are in cache.
        let bs = PARTICLE_BLOCK;
        let xy = sx
            .par_chunks_mut(bs)
            .zip(sy.par_chunks_mut(bs))
            .zip(qx.par_chunks_mut(bs))
            .zip(qy.par_chunks_mut(bs))
            .enumerate();
        bounds = Some(if update_gamma {
            xy.zip(sg.par_chunks_mut(bs).zip(qg.par_chunks_mut(bs)))
                .map(|((c, (((x, y), qx), qy)), (g, qg))| {
                    axpy(c * bs, x, qx, fx);
                    axpy(c * bs, y, qy, fy);
                    axpy(c * bs, g, qg, fg);
                    block_bounds(x, y)
                })
                .reduce(|| NO_BOUNDS, merge_bounds)
        } else {
            xy.map(|(c, (((x, y), qx), qy))| {
                axpy(c * bs, x, qx, fx);
                axpy(c * bs, y, qy, fy);
                block_bounds(x, y)
            })
            .reduce(|| NO_BOUNDS, merge_bounds)
        });
    }
    Ok(bounds.unwrap_or(NO_BOUNDS))
}

/// The 2D vortex particle solver. See the module documentation.
pub struct VortexSolver2 {
    cfg: VortexConfig,
    x: Vec<f64>,
    y: Vec<f64>,
    gamma: Vec<f64>,
    /// Rates at the current positions when `rates_valid`.
    u: Vec<f64>,
    v: Vec<f64>,
    dgamma: Vec<f64>,
    rates_valid: bool,
    max_grad: f64,
    qx: Vec<f64>,
    qy: Vec<f64>,
    qg: Vec<f64>,
    engine: RhsEngine,
    remesher: Remesher2,
    spare: ParticleBuffers2,
    /// Set right after remeshing: the remesher's nodal field is exactly the
    /// P2M of the particles on this lattice (until they move).
    lattice: Option<GridSpec2>,
    diff_a: Vec<f64>,
    /// Without remeshing: ones (the particle volume fractions) for the
    /// coverage P2M, and the last measured overlap error.
    ones: Vec<f64>,
    overlap_error: Option<f64>,
    diff_b: Vec<f64>,
    time: f64,
    steps: u64,
    initial: Diagnostics,
    failure: Option<GuardFailure>,
}

impl VortexSolver2 {
    /// Solver from particles `(x, y, gamma)` (circulations, i.e.
    /// `omega * h^2` for lattice particles).
    pub fn new(
        cfg: VortexConfig,
        x: Vec<f64>,
        y: Vec<f64>,
        gamma: Vec<f64>,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        if x.len() != y.len() || x.len() != gamma.len() {
            return Err(ConfigError::ParticleArrays {
                x: x.len(),
                y: y.len(),
                gamma: gamma.len(),
            });
        }
        let n = x.len();
        let mut s = Self {
            engine: RhsEngine::new(&cfg),
            cfg,
            x,
            y,
            gamma,
            u: vec![0.0; n],
            v: vec![0.0; n],
            dgamma: vec![0.0; n],
            rates_valid: false,
            max_grad: f64::NAN,
            qx: vec![0.0; n],
            qy: vec![0.0; n],
            qg: vec![0.0; n],
            remesher: Remesher2::new(),
            spare: ParticleBuffers2::default(),
            lattice: None,
            diff_a: Vec::new(),
            ones: Vec::new(),
            overlap_error: None,
            diff_b: Vec::new(),
            time: 0.0,
            steps: 0,
            initial: Diagnostics {
                time: 0.0,
                step: 0,
                particles: 0,
                circulation: 0.0,
                abs_circulation: 0.0,
                linear_impulse: [0.0; 2],
                angular_impulse: 0.0,
                abs_angular_impulse: 0.0,
                enstrophy: 0.0,
                max_vorticity: 0.0,
                energy: None,
                overlap_error: None,
                finite: true,
            },
            failure: None,
        };
        s.initial = s.diagnostics();
        Ok(s)
    }

    /// Solver whose particles sample `omega` at the lattice nodes
    /// (`Gamma = omega h^2`), keeping nodes with `|omega| > cutoff max|omega|`.
    /// Free space samples the lattice nodes (multiples of `h`) inside
    /// `bounds = [xmin, xmax, ymin, ymax]`; a periodic domain samples its box
    /// and ignores `bounds`.
    pub fn from_vorticity(
        cfg: VortexConfig,
        bounds: [f64; 4],
        omega: impl Fn(f64, f64) -> f64 + Sync,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let h = cfg.h;
        let grid = match cfg.periodic_grid() {
            Some(g) => g,
            None => {
                let [x0, x1, y0, y1] = bounds;
                if !(bounds.iter().all(|b| b.is_finite()) && x0 < x1 && y0 < y1) {
                    return Err(ConfigError::BadBounds(bounds));
                }
                let i0 = (x0 / h).ceil();
                let j0 = (y0 / h).ceil();
                let nx = ((x1 / h).floor() - i0 + 1.0).max(1.0) as usize;
                let ny = ((y1 / h).floor() - j0 + 1.0).max(1.0) as usize;
                GridSpec2::new(i0 * h, j0 * h, h, nx, ny)
            }
        };
        let vol = h * h;
        let sampled = crate::core::grid::Grid2::from_fn(grid, |x, y| omega(x, y) * vol);
        let mut out = ParticleBuffers2::default();
        let mut counts = Vec::new();
        particles_from_nodes(&grid, &sampled.data, cfg.cutoff, &mut counts, &mut out);
        Self::new(cfg, out.x, out.y, out.w)
    }

    /// Tree depth, leaves and expansion order of the last fast summation.
    pub fn fast_stats(&self) -> Option<FastStats> {
        self.engine.fast_stats
    }

    /// The configuration.
    pub fn config(&self) -> &VortexConfig {
        &self.cfg
    }
    /// Simulated time.
    pub fn time(&self) -> f64 {
        self.time
    }
    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.x.len()
    }
    /// True without particles.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    /// Particle x positions.
    pub fn x(&self) -> &[f64] {
        &self.x
    }
    /// Particle y positions.
    pub fn y(&self) -> &[f64] {
        &self.y
    }
    /// Circulation per particle.
    pub fn gamma(&self) -> &[f64] {
        &self.gamma
    }
    /// Particle volume `h^2` (`omega_p = Gamma_p / volume`).
    pub fn particle_volume(&self) -> f64 {
        self.cfg.h * self.cfg.h
    }
    /// Vorticity per particle, `Gamma_p / h^2`, into `out` (resized).
    pub fn vorticity_into(&self, out: &mut Vec<f64>) {
        let inv = 1.0 / self.particle_volume();
        out.clear();
        out.extend(self.gamma.iter().map(|g| g * inv));
    }
    /// Diagnostics at the start of the run.
    pub fn initial_diagnostics(&self) -> &Diagnostics {
        &self.initial
    }
    /// The failure that stopped the run, if any (further steps return it).
    pub fn failure(&self) -> Option<&GuardFailure> {
        self.failure.as_ref()
    }

    /// Evaluates (if stale) the rates at the current positions.
    fn ensure_rates(&mut self) -> Result<(), GuardFailure> {
        if self.rates_valid {
            return Ok(());
        }
        let n = self.x.len();
        self.u.resize(n, 0.0);
        self.v.resize(n, 0.0);
        self.dgamma.resize(n, 0.0);
        let lattice = self.lattice.as_ref().map(|g| (g, self.remesher.nodal()));
        // Lattice particles: their bounds were found while emitting them.
        let bounds = self.lattice.and(self.remesher.emitted_bounds());
        let g = self.engine.eval(
            &self.cfg,
            self.steps,
            &self.x,
            &self.y,
            &self.gamma,
            &mut self.u,
            &mut self.v,
            &mut self.dgamma,
            true,
            lattice,
            bounds,
        )?;
        self.max_grad = g;
        self.rates_valid = true;
        Ok(())
    }

    /// Particle velocity `(u, v)` at the current positions (one evaluation
    /// if stale; reused by the next step's first RK stage).
    pub fn velocity(&mut self) -> Result<(&[f64], &[f64]), GuardFailure> {
        self.ensure_rates()?;
        Ok((&self.u, &self.v))
    }

    /// `dGamma/dt` per particle (viscous term) at the current positions.
    pub fn circulation_rate(&mut self) -> Result<&[f64], GuardFailure> {
        self.ensure_rates()?;
        Ok(&self.dgamma)
    }

    /// Lagrangian-CFL and diffusion-limited time step at the current state.
    pub fn stable_dt(&mut self) -> Result<StableDt, GuardFailure> {
        self.ensure_rates()?;
        let g = self.max_grad;
        let lcfl_dt = if g > 0.0 {
            self.cfg.lcfl / g
        } else {
            f64::INFINITY
        };
        let diffusion_dt = self.cfg.diffusion_dt_limit();
        Ok(StableDt {
            dt: lcfl_dt.min(diffusion_dt),
            lcfl_dt,
            diffusion_dt,
            max_velocity_gradient: g,
        })
    }

    /// Advances by [`VortexSolver2::stable_dt`].
    pub fn advance(&mut self) -> Result<StepReport, GuardFailure> {
        if let Some(f) = &self.failure {
            return Err(f.clone());
        }
        let dt = match self.stable_dt() {
            Ok(s) => s.dt,
            Err(e) => return Err(self.fail(e)),
        };
        self.step(dt)
    }

    fn fail(&mut self, e: GuardFailure) -> GuardFailure {
        self.failure = Some(e.clone());
        e
    }

    /// One step of size `dt`: RK3 (three RHS evaluations, the first reused
    /// from [`VortexSolver2::stable_dt`] if it was called), then remeshing,
    /// then the guard. `dt` above the diffusion limit is refused with the
    /// state unchanged; other failures leave the state as it was when the
    /// failure was detected and stop the run.
    pub fn step(&mut self, dt: f64) -> Result<StepReport, GuardFailure> {
        if let Some(f) = &self.failure {
            return Err(f.clone());
        }
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(GuardFailure::InvalidTimeStep { dt });
        }
        let limit = self.cfg.diffusion_dt_limit();
        if dt > limit * (1.0 + 1e-12) {
            return Err(GuardFailure::DiffusionLimitExceeded { dt, limit });
        }
        match self.step_inner(dt) {
            Ok(r) => Ok(r),
            Err(e) => Err(self.fail(e)),
        }
    }

    fn step_inner(&mut self, dt: f64) -> Result<StepReport, GuardFailure> {
        self.ensure_rates()?;
        let lcfl_number = dt * self.max_grad;
        let n = self.x.len();
        let step = self.steps;
        let update_gamma = self.cfg.nu > 0.0 && !self.cfg.remesh;
        for q in [&mut self.qx, &mut self.qy] {
            q.clear();
            q.resize(n, 0.0);
        }
        if update_gamma {
            self.qg.clear();
            self.qg.resize(n, 0.0);
        }
        let busy =
            |t: &PhaseTimings| t.grid + t.p2m + t.poisson + t.differencing + t.m2p + t.direct;
        let before = busy(&self.engine.timings);
        let t_rk = Instant::now();
        let bounds = {
            let Self {
                cfg,
                x,
                y,
                gamma,
                u,
                v,
                dgamma,
                qx,
                qy,
                qg,
                engine,
                ..
            } = self;
            rk3_step(
                dt,
                [x, y, gamma],
                [qx, qy, qg],
                [u, v, dgamma],
                true,
                update_gamma,
                |[px, py, pg], [fu, fv, fg], bounds| {
                    engine
                        .eval(cfg, step, px, py, pg, fu, fv, fg, false, None, bounds)
                        .map(|_| ())
                },
            )?
        };
        self.engine.timings.update +=
            t_rk.elapsed().as_secs_f64() - (busy(&self.engine.timings) - before);
        self.rates_valid = false;
        self.lattice = None;
        self.time += dt;
        self.steps += 1;

        let t_remesh = Instant::now();
        let remesh = if self.cfg.remesh {
            Some(self.remesh_and_diffuse(self.cfg.nu * dt, Some(bounds))?)
        } else {
            if let Some(g) = self.cfg.periodic_grid() {
                wrap_into_box(&g, &mut self.x, &mut self.y);
            }
            self.overlap_error = Some(self.measure_overlap()?);
            None
        };
        self.engine.timings.remesh += t_remesh.elapsed().as_secs_f64();
        let t_diag = Instant::now();
        if self.x.len() > self.cfg.guard.max_particles {
            return Err(GuardFailure::TooManyParticles {
                step: self.steps,
                particles: self.x.len(),
                limit: self.cfg.guard.max_particles,
            });
        }
        let diagnostics = self.diagnostics();
        self.check_guard(&diagnostics)?;
        self.engine.timings.diagnostics += t_diag.elapsed().as_secs_f64();
        Ok(StepReport {
            dt,
            lcfl_number,
            diffusion_number: self.cfg.nu * dt / (self.cfg.h * self.cfg.h),
            remesh,
            diagnostics,
            timings: std::mem::take(&mut self.engine.timings),
        })
    }

    /// `max |c - 1|` of the particle coverage `c = sum_p W((x - x_p)/h)`
    /// over the grid nodes where `|P2M(Gamma)| >= 0.1 max`: two P2Ms
    /// (16 nodes per particle each) on the covering grid, run after each
    /// step only when remeshing is off.
    fn measure_overlap(&mut self) -> Result<f64, GuardFailure> {
        let cfg = self.cfg;
        let step = self.steps;
        if self.x.is_empty() {
            return Ok(0.0);
        }
        let grid = match cfg.periodic_grid() {
            Some(g) => g,
            None => GridSpec2::covering(&self.x, &self.y, cfg.h, cfg.margin).ok_or(
                GuardFailure::NonFinite {
                    step,
                    quantity: "particle position",
                },
            )?,
        };
        if grid.len() > cfg.guard.max_grid_nodes {
            return Err(GuardFailure::GridTooLarge {
                step,
                nodes: grid.len(),
                limit: cfg.guard.max_grid_nodes,
            });
        }
        let bc = cfg.boundary();
        self.ones.resize(self.x.len(), 1.0);
        self.diff_a.resize(grid.len(), 0.0);
        self.diff_b.resize(grid.len(), 0.0);
        let p2m = &mut self.engine.p2m;
        let bad = p2m.p2m_2d_scaled(
            &grid,
            bc,
            &self.x,
            &self.y,
            &self.ones,
            1.0,
            &mut self.diff_a,
        ) + p2m.p2m_2d_scaled(
            &grid,
            bc,
            &self.x,
            &self.y,
            &self.gamma,
            1.0,
            &mut self.diff_b,
        );
        if bad > 0 {
            return Err(GuardFailure::ParticlesOutsideGrid { step, count: bad });
        }
        let wmax = self
            .diff_b
            .par_iter()
            .map(|w| w.abs())
            .reduce(|| 0.0, f64::max);
        let threshold = OVERLAP_REGION * wmax;
        Ok(self
            .diff_a
            .par_iter()
            .zip(&self.diff_b)
            .filter(|(_, w)| w.abs() >= threshold)
            .map(|(c, _)| (c - 1.0).abs())
            .reduce(|| 0.0, f64::max))
    }

    /// Remeshes now without diffusion (done automatically, with diffusion,
    /// after each step when `config.remesh`).
    pub fn remesh(&mut self) -> Result<RemeshStats, GuardFailure> {
        self.remesh_and_diffuse(0.0, None)
    }

    /// P2M onto the lattice, `nu_dt > 0`: one Heun diffusion step on it,
    /// then particles at the significant nodes.
    /// `bounds`: of the positions, if known.
    fn remesh_and_diffuse(
        &mut self,
        nu_dt: f64,
        bounds: Option<Bounds>,
    ) -> Result<RemeshStats, GuardFailure> {
        let step = self.steps;
        if self.x.is_empty() {
            return Ok(RemeshStats {
                created: 0,
                dropped_weight: 0.0,
                dropped_abs_weight: 0.0,
                max_abs_weight: 0.0,
                incomplete: 0,
            });
        }
        // Free grids keep `margin >= 4` empty cells: 2 for the M4' support
        // and 2 for the spreading of the Heun step, so no flux leaves.
        let (h, margin) = (self.cfg.h, self.cfg.margin);
        let grid = match self.cfg.periodic_grid() {
            Some(g) => g,
            None => match bounds {
                Some([x0, x1, y0, y1]) => GridSpec2::covering_box(x0, x1, y0, y1, h, margin),
                None => GridSpec2::covering(&self.x, &self.y, h, margin),
            }
            .ok_or(GuardFailure::NonFinite {
                step,
                quantity: "particle position",
            })?,
        };
        if grid.len() > self.cfg.guard.max_grid_nodes {
            return Err(GuardFailure::GridTooLarge {
                step,
                nodes: grid.len(),
                limit: self.cfg.guard.max_grid_nodes,
            });
        }
        let bc = self.cfg.boundary();
        let incomplete = self
            .remesher
            .deposit(&grid, bc, &self.x, &self.y, &self.gamma);
        if incomplete > 0 {
            return Err(GuardFailure::ParticlesOutsideGrid {
                step,
                count: incomplete,
            });
        }
        if nu_dt > 0.0 {
            diffuse_heun(
                self.remesher.nodal_mut(),
                grid.nx,
                grid.ny,
                grid.h,
                bc,
                nu_dt,
                &mut self.diff_a,
                &mut self.diff_b,
            );
        }
        let stats = self.remesher.emit(&grid, self.cfg.cutoff, &mut self.spare);
        std::mem::swap(&mut self.x, &mut self.spare.x);
        std::mem::swap(&mut self.y, &mut self.spare.y);
        std::mem::swap(&mut self.gamma, &mut self.spare.w);
        self.rates_valid = false;
        // The remesher's nodal field is now the P2M of the particles.
        self.lattice = Some(grid);
        Ok(stats)
    }

    /// Grid vorticity `P2M(Gamma) / h^2` of the current particles on the
    /// covering (free) or periodic grid.
    pub fn grid_vorticity(&mut self) -> Result<(GridSpec2, &[f64]), GuardFailure> {
        let lattice = self.lattice.as_ref().map(|g| (g, self.remesher.nodal()));
        let g = self.engine.deposit_vorticity(
            &self.cfg,
            self.steps,
            &self.x,
            &self.y,
            &self.gamma,
            lattice,
            None,
        )?;
        Ok((g, &self.engine.omega))
    }

    /// Diagnostics of the current particles (energy not included: see
    /// [`VortexSolver2::diagnostics_with_energy`]).
    pub fn diagnostics(&self) -> Diagnostics {
        let inv_vol = 1.0 / self.particle_volume();
        #[derive(Clone, Copy)]
        struct Acc {
            c: f64,
            a: f64,
            ix: f64,
            iy: f64,
            ang: f64,
            aang: f64,
            z: f64,
            m: f64,
            finite: bool,
        }
        let zero = Acc {
            c: 0.0,
            a: 0.0,
            ix: 0.0,
            iy: 0.0,
            ang: 0.0,
            aang: 0.0,
            z: 0.0,
            m: 0.0,
            finite: true,
        };
        let merge = |p: Acc, q: Acc| Acc {
            c: p.c + q.c,
            a: p.a + q.a,
            ix: p.ix + q.ix,
            iy: p.iy + q.iy,
            ang: p.ang + q.ang,
            aang: p.aang + q.aang,
            z: p.z + q.z,
            m: p.m.max(q.m),
            finite: p.finite && q.finite,
        };
        let acc = self
            .x
            .par_chunks(PARTICLE_BLOCK)
            .zip(self.y.par_chunks(PARTICLE_BLOCK))
            .zip(self.gamma.par_chunks(PARTICLE_BLOCK))
            .map(|((x, y), g)| {
                // 4 interleaved partial sums: independent add chains.
                let add = |s: &mut Acc, k: usize| {
                    let (px, py, pg) = (x[k], y[k], g[k]);
                    s.c += pg;
                    s.a += pg.abs();
                    s.ix += py * pg;
                    s.iy -= px * pg;
                    s.ang += (px * px + py * py) * pg;
                    s.aang += (px * px + py * py) * pg.abs();
                    s.z += pg * pg;
                    s.m = s.m.max(pg.abs());
                    s.finite &= px.is_finite() & py.is_finite() & pg.is_finite();
                };
                let mut s = [zero; 4];
                let n4 = x.len() / 4 * 4;
                for k in (0..n4).step_by(4) {
                    for (l, sl) in s.iter_mut().enumerate() {
                        add(sl, k + l);
                    }
                }
                for k in n4..x.len() {
                    add(&mut s[0], k);
                }
                let [a, b, c, d] = s;
                merge(merge(a, b), merge(c, d))
            })
            .reduce(|| zero, merge);
        Diagnostics {
            time: self.time,
            step: self.steps,
            particles: self.x.len(),
            circulation: acc.c,
            abs_circulation: acc.a,
            linear_impulse: [acc.ix, acc.iy],
            angular_impulse: acc.ang,
            abs_angular_impulse: acc.aang,
            enstrophy: acc.z * inv_vol,
            max_vorticity: acc.m * inv_vol,
            energy: None,
            overlap_error: self.overlap_error,
            finite: acc.finite,
        }
    }

    /// Diagnostics including the energy `1/2 sum_i psi_i W_i` over grid nodes
    /// (one P2M and Poisson solve).
    pub fn diagnostics_with_energy(&mut self) -> Result<Diagnostics, GuardFailure> {
        let mut d = self.diagnostics();
        if self.x.is_empty() {
            d.energy = Some(0.0);
            return Ok(d);
        }
        let lattice = self.lattice.as_ref().map(|g| (g, self.remesher.nodal()));
        let g = self.engine.deposit_vorticity(
            &self.cfg,
            self.steps,
            &self.x,
            &self.y,
            &self.gamma,
            lattice,
            None,
        )?;
        let e = &mut self.engine;
        e.psi.resize(g.len(), 0.0);
        match e.periodic.as_mut() {
            Some(p) => p.solve_psi(&e.omega, &mut e.psi),
            None => e.free.get(g.nx, g.ny, g.h).solve_psi(&e.omega, &mut e.psi),
        }
        let vol = g.h * g.h;
        let s: f64 = e
            .psi
            .par_chunks(8192)
            .zip(e.omega.par_chunks(8192))
            .map(|(p, w)| p.iter().zip(w).map(|(a, b)| a * b).sum::<f64>())
            .sum();
        d.energy = Some(0.5 * s * vol);
        Ok(d)
    }

    /// Checks `d` against the initial diagnostics and the guard limits.
    pub fn check_guard(&self, d: &Diagnostics) -> Result<(), GuardFailure> {
        let lim = &self.cfg.guard;
        let step = d.step;
        if !d.finite || !d.circulation.is_finite() || !d.enstrophy.is_finite() {
            return Err(GuardFailure::NonFinite {
                step,
                quantity: "particle data",
            });
        }
        let i = &self.initial;
        if i.abs_circulation > 0.0 {
            let rel = (d.circulation - i.circulation).abs() / i.abs_circulation;
            if rel > lim.max_circulation_drift {
                return Err(GuardFailure::CirculationDrift {
                    step,
                    initial: i.circulation,
                    current: d.circulation,
                    relative: rel,
                    limit: lim.max_circulation_drift,
                });
            }
        }
        if self.cfg.domain == Domain::FreeSpace
            && i.abs_circulation > 0.0
            && i.abs_angular_impulse > 0.0
        {
            let radius = (i.abs_angular_impulse / i.abs_circulation).sqrt();
            let dl = ((d.linear_impulse[0] - i.linear_impulse[0]).powi(2)
                + (d.linear_impulse[1] - i.linear_impulse[1]).powi(2))
            .sqrt()
                / (i.abs_circulation * radius);
            let expected =
                i.angular_impulse + 4.0 * self.cfg.nu * i.circulation * (d.time - i.time);
            let da = (d.angular_impulse - expected).abs() / i.abs_angular_impulse;
            for (quantity, relative) in [("linear", dl), ("angular", da)] {
                if relative > lim.max_impulse_drift {
                    return Err(GuardFailure::ImpulseDrift {
                        step,
                        quantity,
                        relative,
                        limit: lim.max_impulse_drift,
                    });
                }
            }
        }
        if let Some(error) = d.overlap_error {
            if error > lim.max_overlap_error {
                return Err(GuardFailure::OverlapLost {
                    step,
                    error,
                    limit: lim.max_overlap_error,
                });
            }
        }
        if i.max_vorticity > 0.0 {
            let ratio = d.max_vorticity / i.max_vorticity;
            if ratio > lim.max_vorticity_growth {
                return Err(GuardFailure::VorticityGrowth {
                    step,
                    initial_max: i.max_vorticity,
                    current_max: d.max_vorticity,
                    ratio,
                    limit: lim.max_vorticity_growth,
                });
            }
        }
        if i.enstrophy > 0.0 {
            let ratio = d.enstrophy / i.enstrophy;
            if ratio > lim.max_enstrophy_growth {
                return Err(GuardFailure::EnstrophyGrowth {
                    step,
                    initial: i.enstrophy,
                    current: d.enstrophy,
                    ratio,
                    limit: lim.max_enstrophy_growth,
                });
            }
        }
        Ok(())
    }
}

/// Wraps positions into the periodic box of `g`.
fn wrap_into_box(g: &GridSpec2, x: &mut [f64], y: &mut [f64]) {
    let (lx, ly) = g.lengths();
    let (x0, y0) = (g.x0, g.y0);
    x.par_chunks_mut(PARTICLE_BLOCK).for_each(|c| {
        for v in c {
            *v = x0 + (*v - x0).rem_euclid(lx);
        }
    });
    y.par_chunks_mut(PARTICLE_BLOCK).for_each(|c| {
        for v in c {
            *v = y0 + (*v - y0).rem_euclid(ly);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solvers::vortex::initial_conditions::*;
    use std::f64::consts::PI;

    /// Relative L2 error of the particle vorticity against `exact`.
    fn vorticity_error(s: &VortexSolver2, exact: impl Fn(f64, f64) -> f64) -> f64 {
        let inv = 1.0 / s.particle_volume();
        let (mut num, mut den) = (0.0, 0.0);
        for p in 0..s.len() {
            let e = exact(s.x()[p], s.y()[p]);
            num += (s.gamma()[p] * inv - e).powi(2);
            den += e * e;
        }
        (num / den).sqrt()
    }

    fn sci(v: &[f64]) -> String {
        v.iter()
            .map(|x| format!("{x:.3e}"))
            .collect::<Vec<_>>()
            .join(", ")
    }

    fn order(e: &[f64]) -> Vec<f64> {
        e.windows(2).map(|w| (w[0] / w[1]).log2()).collect()
    }

    /// Exact velocity of a set of Gaussian blobs (each with its own core).
    fn blobs_velocity(blobs: &[GaussianBlob], x: &[f64], y: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (mut u, mut v) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        let (mut a, mut b) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        for q in blobs {
            let src = Blobs {
                x: &[q.x],
                y: &[q.y],
                gamma: &[q.circulation],
                sigma: q.sigma,
            };
            biot_savart_2d(&src, x, y, &mut a, &mut b);
            for k in 0..x.len() {
                u[k] += a[k];
                v[k] += b[k];
            }
        }
        (u, v)
    }

    fn rel_l2_vec(u: &[f64], v: &[f64], ue: &[f64], ve: &[f64]) -> f64 {
        let mut num = 0.0;
        let mut den = 0.0;
        for k in 0..u.len() {
            num += (u[k] - ue[k]).powi(2) + (v[k] - ve[k]).powi(2);
            den += ue[k].powi(2) + ve[k].powi(2);
        }
        (num / den).sqrt()
    }

    /// VIC and direct Biot-Savart velocities of the same lattice particles
    /// (random Gaussian blobs, and a smooth Lamb-Oseen vortex) agree better
    /// and better, at second order in h; both converge to the exact velocity.
    #[test]
    fn vic_matches_direct_at_second_order() {
        let blobs = random_blobs(2024, 6, [-0.5, 0.5, -0.5, 0.5], 1.0, [0.2, 0.3]);
        let lamb = [GaussianBlob {
            x: 0.1,
            y: -0.05,
            circulation: 1.0,
            sigma: 0.3,
        }];
        for (name, field) in [("random blobs", &blobs[..]), ("Gaussian vortex", &lamb[..])] {
            let mut diff = Vec::new();
            let mut e_vic = Vec::new();
            let mut e_dir = Vec::new();
            for h in [0.1, 0.05, 0.025] {
                let cfg = VortexConfig::free_space(h, 0.0);
                let mut s = VortexSolver2::from_vorticity(cfg, [-2.5, 2.5, -2.5, 2.5], |x, y| {
                    blobs_omega(field, x, y)
                })
                .unwrap();
                let (u, v) = s.velocity().unwrap();
                let (u, v) = (u.to_vec(), v.to_vec());
                // ~1500 targets spread over the particles.
                let stride = (s.len() / 1500).max(1);
                let idx: Vec<usize> = (0..s.len()).step_by(stride).collect();
                let tx: Vec<f64> = idx.iter().map(|&k| s.x()[k]).collect();
                let ty: Vec<f64> = idx.iter().map(|&k| s.y()[k]).collect();
                let uv: Vec<f64> = idx.iter().map(|&k| u[k]).collect();
                let vv: Vec<f64> = idx.iter().map(|&k| v[k]).collect();
                let src = Blobs {
                    x: s.x(),
                    y: s.y(),
                    gamma: s.gamma(),
                    sigma: h,
                };
                let (mut ud, mut vd) = (vec![0.0; tx.len()], vec![0.0; tx.len()]);
                biot_savart_2d(&src, &tx, &ty, &mut ud, &mut vd);
                let (ue, ve) = blobs_velocity(field, &tx, &ty);
                diff.push(rel_l2_vec(&uv, &vv, &ud, &vd));
                e_vic.push(rel_l2_vec(&uv, &vv, &ue, &ve));
                e_dir.push(rel_l2_vec(&ud, &vd, &ue, &ve));
            }
            let (pd, pv, pe) = (order(&diff), order(&e_vic), order(&e_dir));
            let diff_s = sci(&diff);
            let e_vic_s = sci(&e_vic);
            let e_dir_s = sci(&e_dir);
            eprintln!(
                "{name}: |vic-direct| [{diff_s}] orders {pd:.2?}; vic-exact [{e_vic_s}] orders {pv:.2?}; direct-exact [{e_dir_s}] orders {pe:.2?}"
            );
            assert!(
                pd.iter().all(|&p| p > 1.8),
                "{name}: vic vs direct orders {pd:?}, differences {diff:?}"
            );
            assert!(
                pv[1] > 1.8 && pe[1] > 1.8,
                "{name}: orders vs exact vic {pv:?} direct {pe:?}"
            );
        }
    }

    /// Viscous Lamb-Oseen vortex in free space with remeshing every step:
    /// relative L2 vorticity error converges at second order in h.
    #[test]
    fn lamb_oseen_free_space_converges_second_order() {
        let (circ, nu, t_end) = (PI, 0.01, 4.0);
        // Core radius^2 = 4 nu (t0 + t) = 1 at t = 0.
        let core2 = |t: f64| 1.0 + 4.0 * nu * t;
        let mut errs = Vec::new();
        let mut counts = Vec::new();
        for h in [0.25, 0.125, 0.0625] {
            let cfg = VortexConfig::free_space(h, nu);
            let mut s = VortexSolver2::from_vorticity(cfg, [-5.5, 5.5, -5.5, 5.5], |x, y| {
                lamb_oseen_omega(x, y, circ, core2(0.0))
            })
            .unwrap();
            let steps = (t_end / (0.5 * h)).round() as usize;
            let dt = t_end / steps as f64;
            for _ in 0..steps {
                let r = s.step(dt).unwrap_or_else(|e| panic!("h={h}: {e}"));
                assert!(r.diffusion_number <= 0.25);
            }
            errs.push(vorticity_error(&s, |x, y| {
                lamb_oseen_omega(x, y, circ, core2(t_end))
            }));
            counts.push(s.len());
        }
        let p = order(&errs);
        let errs_s = sci(&errs);
        eprintln!("Lamb-Oseen (nu={nu}, T={t_end}): rel L2 errors [{errs_s}], orders {p:.2?}, particles {counts:?}");
        assert!(
            p.iter().all(|&q| q >= 1.8),
            "Lamb-Oseen orders {p:?}, errors {errs:?}"
        );
    }

    /// Viscous Taylor-Green vortex in the periodic box [0, 2 pi]^2.
    #[test]
    fn taylor_green_periodic_converges_second_order() {
        let (nu, t_end) = (0.02, 1.0);
        let tau = 2.0 * PI;
        let mut errs = Vec::new();
        for n in [16usize, 32, 64] {
            let h = tau / n as f64;
            let cfg = VortexConfig::periodic(0.0, 0.0, tau, tau, h, nu);
            let mut s = VortexSolver2::from_vorticity(cfg, [0.0; 4], |x, y| {
                taylor_green_omega(x, y, nu, 0.0)
            })
            .unwrap();
            let steps = (t_end / (0.5 * h)).ceil() as usize;
            let dt = t_end / steps as f64;
            for _ in 0..steps {
                s.step(dt).unwrap_or_else(|e| panic!("n={n}: {e}"));
            }
            errs.push(vorticity_error(&s, |x, y| {
                taylor_green_omega(x, y, nu, t_end)
            }));
            let d = s.diagnostics();
            assert!(
                d.circulation.abs() < 1e-12 * d.abs_circulation,
                "TG circulation {}",
                d.circulation
            );
        }
        let p = order(&errs);
        let errs_s = sci(&errs);
        eprintln!("Taylor-Green (nu={nu}, T={t_end}): rel L2 errors [{errs_s}], orders {p:.2?}");
        assert!(
            p.iter().all(|&q| q >= 1.8),
            "Taylor-Green orders {p:?}, errors {errs:?}"
        );
    }

    /// Inviscid merger of two co-rotating vortices: circulation is conserved
    /// to round-off (cut-off 0), impulses drift only by the tiny momentum
    /// errors of the VIC interpolation.
    #[test]
    fn inviscid_invariants() {
        let pair = corotating_pair(1.0, 1.0, 0.2);
        let mut cfg = VortexConfig::free_space(0.05, 0.0);
        cfg.cutoff = 0.0;
        let mut s = VortexSolver2::from_vorticity(cfg, [-2.0, 2.0, -1.5, 1.5], |x, y| {
            blobs_omega(&pair, x, y)
        })
        .unwrap();
        let d0 = s.diagnostics_with_energy().unwrap();
        let mut last = d0;
        for _ in 0..25 {
            last = s.advance().unwrap().diagnostics;
        }
        let d1 = s.diagnostics_with_energy().unwrap();
        let dc = (last.circulation - d0.circulation).abs() / d0.abs_circulation;
        let scale = d0.abs_circulation * 1.0; // impulse scale: Gamma * separation
        let di = ((last.linear_impulse[0] - d0.linear_impulse[0]).powi(2)
            + (last.linear_impulse[1] - d0.linear_impulse[1]).powi(2))
        .sqrt()
            / scale;
        let da = (last.angular_impulse - d0.angular_impulse).abs() / d0.angular_impulse.abs();
        let de = (d1.energy.unwrap() - d0.energy.unwrap()).abs() / d0.energy.unwrap().abs();
        eprintln!(
            "inviscid pair, 25 LCFL=0.5 steps to t={:.2}: circulation drift {dc:.2e}, linear impulse drift {di:.2e}, angular impulse drift {da:.2e}, energy drift {de:.2e}, enstrophy ratio {:.4}",
            last.time,
            last.enstrophy / d0.enstrophy
        );
        assert!(dc < 1e-13, "circulation drift {dc:e}");
        assert!(di < 1e-4, "linear impulse drift {di:e}");
        assert!(da < 1e-3, "angular impulse drift {da:e}");
        assert!(de < 1e-3, "energy drift {de:e}");
        assert!(last.enstrophy <= d0.enstrophy * 1.0001, "enstrophy grew");
    }

    /// Without remeshing, the particles of a (steady, inviscid) Lamb-Oseen
    /// vortex are sheared apart by the differential rotation, overlap is lost
    /// and the grid vorticity they represent degrades with time; remeshing
    /// every step keeps it accurate. The overlap guard (off for the error
    /// measurement) stops the unremeshed run once the error has grown.
    #[test]
    fn loss_of_overlap_without_remeshing() {
        let circ = 4.0 * PI; // omega_max = 4, core rotation period ~ 3.1
        let exact = |x: f64, y: f64| lamb_oseen_omega(x, y, circ, 1.0);
        let run = |remesh: bool| {
            let mut cfg = VortexConfig::free_space(0.125, 0.0);
            cfg.remesh = remesh;
            cfg.guard.max_overlap_error = f64::INFINITY;
            let mut s = VortexSolver2::from_vorticity(cfg, [-5.0, 5.0, -5.0, 5.0], exact).unwrap();
            let mut errs = Vec::new();
            for steps in [5, 15, 40] {
                for _ in 0..steps {
                    s.step(0.1).unwrap();
                }
                let (g, w) = s.grid_vorticity().unwrap();
                let (mut num, mut den) = (0.0, 0.0);
                for j in 0..g.ny {
                    for i in 0..g.nx {
                        let (x, y) = g.node(i, j);
                        let e = exact(x, y);
                        num += (w[g.index(i, j)] - e).powi(2);
                        den += e * e;
                    }
                }
                errs.push((num / den).sqrt());
            }
            errs
        };
        let with = run(true);
        let without = run(false);
        let with_s = sci(&with);
        let without_s = sci(&without);
        eprintln!("Lamb-Oseen grid-vorticity error at t = 0.5, 2, 6: remeshed [{with_s}], not remeshed [{without_s}]");
        assert!(
            without[2] > 20.0 * with[2],
            "no-remesh error {:.3e} should exceed 20x the remeshed {:.3e}",
            without[2],
            with[2]
        );
        assert!(
            without[0] < without[1] && without[1] < without[2] && without[2] > 3.0 * without[0],
            "no-remesh error should grow: {without:?}"
        );
        // With the default guard the unremeshed run fails as overlap lost.
        let mut cfg = VortexConfig::free_space(0.125, 0.0);
        cfg.remesh = false;
        let mut s = VortexSolver2::from_vorticity(cfg, [-5.0, 5.0, -5.0, 5.0], exact).unwrap();
        let mut overlap = Vec::new();
        let failure = loop {
            match s.step(0.1) {
                Ok(r) => overlap.push(r.diagnostics.overlap_error.unwrap()),
                Err(e) => break e,
            }
            assert!(
                s.steps() < 60,
                "the guard should fire before t = 6: {overlap:?}"
            );
        };
        eprintln!(
            "overlap guard: {failure} (coverage error per step {})",
            sci(&overlap)
        );
        assert!(
            matches!(failure, GuardFailure::OverlapLost { step, .. } if step > 5),
            "{failure}"
        );
        // Remeshed, the coverage is not measured (it is 1 by construction).
        let mut s = VortexSolver2::from_vorticity(
            VortexConfig::free_space(0.125, 0.0),
            [-5.0, 5.0, -5.0, 5.0],
            exact,
        )
        .unwrap();
        assert_eq!(s.step(0.1).unwrap().diagnostics.overlap_error, None);
    }

    /// A Lagrangian CFL far above 1 makes RK3 unstable on the vortex's
    /// rotation; the guard reports the failure as data. LCFL 0.5 is fine.
    #[test]
    fn guard_reports_failure_at_large_lcfl() {
        let circ = 4.0 * PI;
        let make = |lcfl: f64| {
            let mut cfg = VortexConfig::free_space(0.125, 0.0);
            cfg.lcfl = lcfl;
            VortexSolver2::from_vorticity(cfg, [-5.0, 5.0, -5.0, 5.0], |x, y| {
                lamb_oseen_omega(x, y, circ, 1.0)
            })
            .unwrap()
        };
        let mut ok = make(0.5);
        for _ in 0..10 {
            ok.advance()
                .unwrap_or_else(|e| panic!("LCFL 0.5 must be stable: {e}"));
        }
        let mut bad = make(20.0);
        let mut outcome = None;
        for k in 0..10 {
            match bad.advance() {
                Ok(r) => assert!(r.lcfl_number > 19.0, "lcfl number {}", r.lcfl_number),
                Err(e) => {
                    outcome = Some((k, e));
                    break;
                }
            }
        }
        let (k, e) = outcome.expect("LCFL = 20 ran 10 steps without the guard firing");
        eprintln!("LCFL=20: guard fired at step {k}: {e}");
        assert!(
            !matches!(
                e,
                GuardFailure::DiffusionLimitExceeded { .. } | GuardFailure::InvalidTimeStep { .. }
            ),
            "{e}"
        );
        // The failure sticks.
        assert_eq!(bad.advance().unwrap_err(), e);
    }

    #[test]
    fn diffusion_limit_is_enforced_and_reported() {
        let nu = 0.05;
        let cfg = VortexConfig::free_space(0.1, nu);
        let mut s = VortexSolver2::from_vorticity(cfg, [-3.5, 3.5, -3.5, 3.5], |x, y| {
            lamb_oseen_omega(x, y, 1.0, 0.5)
        })
        .unwrap();
        let sdt = s.stable_dt().unwrap();
        assert!((sdt.diffusion_dt - 0.01 / (4.0 * nu)).abs() < 1e-15);
        let limit = sdt.diffusion_dt;
        assert!(sdt.dt <= limit && sdt.dt <= sdt.lcfl_dt);
        let before = s.x().to_vec();
        match s.step(2.0 * limit) {
            Err(GuardFailure::DiffusionLimitExceeded { dt, limit: l }) => assert!(dt > l),
            other => panic!("expected refusal, got {other:?}"),
        }
        assert_eq!(s.x(), &before[..]);
        assert_eq!(s.time(), 0.0);
        assert!(matches!(
            s.step(-1.0),
            Err(GuardFailure::InvalidTimeStep { .. })
        ));
        // At the limit the run is stable and dissipative.
        let z0 = s.diagnostics().enstrophy;
        let mut dropped = 0.0;
        for _ in 0..20 {
            dropped += s.step(limit).unwrap().remesh.unwrap().dropped_weight;
        }
        let d = s.diagnostics();
        assert!(d.enstrophy < z0, "viscous enstrophy must decay");
        let c0 = s.initial_diagnostics().circulation;
        assert!((c0 - 1.0).abs() < 1e-7, "sampled circulation {c0}");
        let dc = d.circulation - c0;
        eprintln!(
            "viscous Lamb-Oseen at nu dt/h^2 = 1/4, 20 steps: circulation change {dc:.3e}, weight dropped by the cut-off {dropped:.3e}"
        );
        // Grid diffusion is exactly conservative: only the cut-off loses circulation.
        assert!(
            (dc + dropped).abs() < 1e-13,
            "circulation change {dc:e} vs dropped {dropped:e}"
        );
        assert!(dc.abs() < 1e-6);
        // Angular impulse grows as 4 nu Gamma t.
        let a0 = s.initial_diagnostics().angular_impulse;
        let rate = (d.angular_impulse - a0) / s.time();
        assert!(
            (rate - 4.0 * nu).abs() < 1e-2 * 4.0 * nu,
            "d(angular impulse)/dt {rate} vs {}",
            4.0 * nu
        );
    }

    /// Without remeshing, diffusion is part of the RK right-hand side
    /// (Algorithm 1): over a short time (before overlap is lost) the particle
    /// vorticity follows the viscous Lamb-Oseen decay as well as the
    /// remeshed run does.
    #[test]
    fn viscous_without_remeshing_uses_stage_diffusion() {
        let (circ, nu) = (PI, 0.02);
        let core2 = |t: f64| 1.0 + 4.0 * nu * t;
        let run = |remesh: bool| {
            let mut cfg = VortexConfig::free_space(0.125, nu);
            cfg.remesh = remesh;
            // M2P of lap(omega) to off-lattice particles is not exactly
            // conservative (partition of unity holds only on the lattice).
            cfg.guard.max_circulation_drift = 1e-4;
            let mut s = VortexSolver2::from_vorticity(cfg, [-5.5, 5.5, -5.5, 5.5], |x, y| {
                lamb_oseen_omega(x, y, circ, core2(0.0))
            })
            .unwrap();
            for _ in 0..10 {
                s.step(0.1).unwrap();
            }
            let e = vorticity_error(&s, |x, y| lamb_oseen_omega(x, y, circ, core2(1.0)));
            let d = s.diagnostics();
            let i = s.initial_diagnostics();
            (
                e,
                d.max_vorticity,
                (d.circulation - i.circulation).abs() / i.abs_circulation,
            )
        };
        let (e_r, z_r, c_r) = run(true);
        let (e_n, z_n, c_n) = run(false);
        let decayed = circ / (PI * core2(1.0));
        eprintln!(
            "viscous Lamb-Oseen t=1: error remeshed {e_r:.3e}, stage diffusion without remeshing {e_n:.3e}; max omega {z_r:.5} / {z_n:.5} (exact {decayed:.5}, inviscid 1); circulation drift {c_r:.1e} / {c_n:.1e}"
        );
        assert!(e_n < 5e-3 && e_r < 2e-3, "errors {e_n:e} {e_r:e}");
        assert!(
            (z_n - decayed).abs() < 0.05 * (1.0 - decayed),
            "stage diffusion: max omega {z_n} vs exact {decayed}"
        );
        assert!(
            c_r < 1e-6 && c_n < 1e-4,
            "circulation drifts {c_r:e} {c_n:e}"
        );
    }

    /// The direct Biot-Savart solver (viscous, diffusion on the grid) and VIC
    /// give the same evolution of a co-rotating pair.
    #[test]
    fn direct_and_vic_runs_agree() {
        let pair = corotating_pair(1.0, 1.0, 0.25);
        let h = 0.05;
        let mut a = VortexConfig::free_space(h, 1e-3);
        a.method = VelocityMethod::Direct { sigma: h };
        let b = VortexConfig::free_space(h, 1e-3);
        let mut sa = VortexSolver2::from_vorticity(a, [-1.8, 1.8, -1.3, 1.3], |x, y| {
            blobs_omega(&pair, x, y)
        })
        .unwrap();
        let mut sb = VortexSolver2::from_vorticity(b, [-1.8, 1.8, -1.3, 1.3], |x, y| {
            blobs_omega(&pair, x, y)
        })
        .unwrap();
        let dt = sb.stable_dt().unwrap().dt;
        for _ in 0..4 {
            sa.step(dt).unwrap();
            sb.step(dt).unwrap();
        }
        let (da, db) = (sa.diagnostics(), sb.diagnostics());
        let rel = |p: f64, q: f64| (p - q).abs() / q.abs();
        eprintln!(
            "direct vs vic after 4 steps: angular impulse {:.6} vs {:.6}, enstrophy {:.6} vs {:.6}",
            da.angular_impulse, db.angular_impulse, da.enstrophy, db.enstrophy
        );
        assert!(rel(da.angular_impulse, db.angular_impulse) < 1e-3);
        assert!(rel(da.enstrophy, db.enstrophy) < 1e-2);
        assert!((da.circulation - 2.0).abs() < 1e-6);
    }

    #[test]
    fn configuration_errors_are_reported() {
        let bad_h = VortexConfig::free_space(0.0, 0.0);
        assert!(matches!(
            VortexSolver2::new(bad_h, vec![], vec![], vec![]),
            Err(ConfigError::BadSpacing(_))
        ));
        let mut c = VortexConfig::periodic(0.0, 0.0, 1.0, 1.0, 0.3, 0.0);
        assert!(matches!(
            VortexSolver2::new(c, vec![], vec![], vec![]),
            Err(ConfigError::PeriodicBoxNotMultipleOfH { .. })
        ));
        c.h = 0.125;
        c.method = VelocityMethod::Direct { sigma: 0.1 };
        assert_eq!(
            VortexSolver2::new(c, vec![], vec![], vec![]).err(),
            Some(ConfigError::DirectNeedsFreeSpace)
        );
        let ok = VortexConfig::free_space(0.1, 0.0);
        assert!(matches!(
            VortexSolver2::new(ok, vec![0.0], vec![], vec![]),
            Err(ConfigError::ParticleArrays { .. })
        ));
        // Empty runs are harmless.
        let mut e = VortexSolver2::new(ok, vec![], vec![], vec![]).unwrap();
        assert_eq!(e.stable_dt().unwrap().dt, f64::INFINITY);
        assert!(e.step(0.1).is_ok());
    }
}
