//! `sph2d` and `sph3d`: free-surface liquids with walls of dummy particles
//! (Adami et al. 2012), weakly compressible pressure (`method.pressure =
//! "wcsph"`, [`super::wcsph`]) or divergence-free SPH (`"dfsph"`,
//! [`super::dfsph`]). One generic state for `D` = 2 and 3.
//!
//! A `wcsph` step: sort the particles by cell (permuting every array), build
//! the neighbour lists with a 5 % skin, then the Williamson low-storage
//! Runge-Kutta stages of `(x, v, rho)`, each one extrapolating the wall
//! pressures and evaluating the rates; then particle shifting.
//!
//! Initial state (`wcsph`): a column at rest starts in hydrostatic
//! equilibrium, its densities from the inverted Tait equation of the
//! weight above each particle and its layers (and the walls' beside it)
//! compressed to match (`compressed_height`).
//!
//! A `dfsph` step: predict the velocities with the non-pressure forces, the
//! constant-density solve, the position update, the sort and neighbour
//! lists, densities and factors, the divergence-free solve, and the
//! non-pressure forces of the next step (`time.integrator` does not apply:
//! the method fixes its own symplectic-Euler order).
//!
//! Time step (the smallest limit; `dt_limit` names it): `wcsph` the
//! acoustic CFL, the viscous and the force limit; `dfsph` the velocity
//! CFL, the viscous and the force limit, and the CFL of the pressure's
//! speed `sqrt(p / rho)` (`"pressure"`, [`Liquid::limits`]), which binds a
//! deep column at rest. The force limit takes at least the preset's full
//! gravity, so that a ramped start keeps its steps.
use rayon::prelude::*;

use super::adami2012_walls::{extrapolate, WallInputs};
use super::dfsph::{self, Buffers, Geometry, Pairs, Settings, SolveReport, SurfaceDensity};
use super::lattice;
use super::presets::{Layout, Preset, PRESETS};
use super::wcsph::{hydrostatic_density, rates, shifting, Physics, State};
use super::{check_time_section, percentile_abs};
use crate::core::integrators::Integrator;
use crate::core::neighbours::{CellList, NeighbourList};
use crate::core::parallel::LIGHT_PASS_MIN_LEN;
use crate::core::sph_kernels::{FixedKernel, KernelKind};
use crate::scene::{Bound, Errors, Scene, SceneError, TableReader};
use crate::solvers::{select_fields, Configured, Diagnostics, Estimate, Failure, Frame, Solver};

/// Fields a frame may carry.
pub const FIELDS: &[&str] = &["u", "v", "w", "rho", "p", "speed", "id"];
/// Pressure methods.
pub const PRESSURES: &[&str] = &["wcsph", "dfsph"];
/// `[method]` keys that only `wcsph` reads.
const WCSPH_KEYS: &[&str] = &[
    "density_diffusion",
    "delta",
    "shifting",
    "shifting_coefficient",
    "background_pressure",
];
/// `[method]` keys that only `dfsph` reads.
const DFSPH_KEYS: &[&str] = &[
    "density_tolerance",
    "divergence_tolerance",
    "max_iterations",
    "max_divergence_iterations",
    "surface_density",
    "residual",
];

/// The pressure method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pressure {
    /// Weakly compressible (Tait equation of state).
    Wcsph,
    /// Divergence-free SPH with its solver settings.
    Dfsph(Settings),
}
/// Tait exponent.
const GAMMA: f64 = 7.0;
/// Courant number of `dfsph`'s pressure limit `dt <= C h / sqrt(p / rho)`
/// ([`Liquid::limits`]), with `p / rho` the 99th percentile of the density
/// solve's `k`. On the tanks at rest (density tolerance 1e-5) the column
/// bounced in a two-step cycle at 0.98 (3D, h/dx = 1.3, H/dx = 20: failed
/// at t = 0.45) and 1.28 (2D, H/dx = 40) and kept still at 0.85 and 0.75.
/// Smaller is not better at a fixed per-step tolerance: the 2D tank's
/// pressure (H/dx = 20) was 0.96 % off at 0.75, 1.32 % at 0.6 and 1.69 %
/// at 0.4, with 42, 190 and 116 density iterations per step.
const PRESSURE_COURANT: f64 = 0.75;
/// The `hydrostatic_tank` preset's default `method.density_tolerance`
/// under `dfsph` (the general default is 5e-4, 0.05 %): the density
/// solve's slack, different from step to step, pumps a column at rest.
/// The 2D tank at H/dx = 20 (the preset's other defaults) moved at 1.9e-2
/// sqrt(g H) at t = 2 with its pressure 3.7 % off (worst frame of t =
/// 0.5-2) at 5e-4, 5.1e-3 and 2.7 % at 1e-4, and stays below 9.5e-4 from
/// t = 0.25 to 6 at 1e-5, 0.86 % off (at 1e-6 below 2.5e-4, 0.76 %; at
/// H/dx = 40 the same column needs 1e-6: 2-7e-3 at 1e-5). There the
/// divergence solve takes its one iteration at 0.1/s, 0.03 and 0.01 alike
/// (the same run to the digit) and at the default 0.1 % per step; before
/// the tank had its own density tolerance and surface density (5e-4,
/// summation, h/dx = 1.5) the column breathed on the divergence solve's
/// slack (11.0 % off at 0.1/s, 1.57 % at 0.01, which the preset then
/// defaulted to).
pub const TANK_DENSITY_TOLERANCE: f64 = 1e-5;

/// Default `method.h_ratio` (smoothing length over spacing): 1.5 in 2D,
/// 1.3 in 3D. On the initial lattice the kernel-gradient sum
/// `-sum_j V_j y_ij^2 F_ij`, which the pressure gradient, the divergence
/// and the viscous term rest on and which is 1 in the continuum, is for
/// Wendland C2 0.974 at h/dx = 1.3 in 2D and 0.997 at 1.5 (3D: 0.979 at
/// 1.3, 1.0006 at 1.5): at 1.3 a hydrostatic column needs a pressure
/// gradient 2.6 % steeper than rho0 g, and a tank at rest developed a
/// growing circulation (2e-2 sqrt(g H) by t = 1.5) that 1.5 does not. 3D
/// keeps 1.3 for the cost of its neighbour sums (81 lattice neighbours
/// instead of 93, and a search volume 1.5x smaller); its validation is
/// the 2D one. Neither lattice is stable at rest under pressure: the tank
/// preset has its own ([`tank_h_ratio`]).
pub fn default_h_ratio(dim: usize) -> f64 {
    if dim <= 2 {
        1.5
    } else {
        1.3
    }
}

/// Default `method.h_ratio` of `hydrostatic_tank` (both pressure
/// methods), where the kernel has one: a ratio at which the initial square (cubic) lattice
/// is stable at rest under pressure ([`lattice::lattice_shear_stiffness`]
/// not negative), near the middle of its window. Wendland C2: 1.39 in 2D
/// (window 1.38-1.39 on the analysis' grid, 1.37-1.40 on a coarser one),
/// 1.42 in 3D (1.39-1.46); the cubic spline: 1.2 in 2D (none in 3D). At
/// the general defaults ([`default_h_ratio`]) a shear of columns grows
/// from the lattice (2D at 1.5: from t = 2 at H/dx = 20 and from t = 1 at
/// H/dx = 40, saturating near 5e-3 sqrt(g H)); at 1.39 the 2D tank stays
/// below 3e-4 sqrt(g H) to t = 10 at H/dx = 20 and to t = 5 at H/dx = 40,
/// decaying to 2e-5. A flow disorders the lattice and keeps the general
/// default, which is more accurate there: Taylor-Green at t = 2 is 0.6 %
/// off at 1.5 and 8 % at 1.4, Poiseuille 0.66 % and 1.0 %. `dfsph`'s tank
/// needs the stable lattice too: with its other tank defaults at h/dx =
/// 1.5 the shear of columns grew from t = 2.5 (6e-3 sqrt(g H) at t =
/// 3.25), at 1.39 it stays below 9.5e-4 to t = 6
/// (`dfsph_hydrostatic_tank_particles_stay_at_rest`).
pub fn tank_h_ratio(kernel: KernelKind, dim: usize) -> Option<f64> {
    match (kernel, dim) {
        (KernelKind::WendlandC2, 2) => Some(1.39),
        (KernelKind::WendlandC2, 3) => Some(1.42),
        (KernelKind::CubicSpline, 2) => Some(1.2),
        _ => None,
    }
}

/// A validated liquid scene.
#[derive(Debug, Clone)]
pub struct LiquidConfig<const D: usize> {
    /// The preset.
    pub preset: Preset,
    /// Particle spacing.
    pub dx: f64,
    /// Kernel.
    pub kernel: KernelKind,
    /// Smoothing length over spacing.
    pub h_ratio: f64,
    /// Reference density.
    pub rho0: f64,
    /// Gravity magnitude.
    pub g: f64,
    /// Kinematic viscosity.
    pub nu: f64,
    /// Pressure method.
    pub pressure: Pressure,
    /// Speed of sound (`dfsph`: the signal speed of the artificial
    /// viscosity only).
    pub c0: f64,
    /// Courant number of the acoustic limit (`dfsph`: of the velocity
    /// limit `dt <= cfl h / |v|max`).
    pub cfl: f64,
    /// Monaghan artificial viscosity.
    pub alpha: f64,
    /// Density diffusion coefficient (0 when off).
    pub delta: f64,
    /// Shifting coefficient (0 when off).
    pub shifting: f64,
    /// Background pressure added to the equation of state (periodic
    /// presets only; a free surface needs 0).
    pub background_pressure: f64,
    /// Guard: largest allowed 99th percentile of |rho / rho0 - 1|.
    pub max_density_error: f64,
    /// Wall layers.
    pub layers: usize,
    /// Integrator.
    pub integrator: Integrator,
    fields: Vec<String>,
}

/// Reads the `sph2d`/`sph3d` part of a scene.
pub fn configure<const D: usize>(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    Ok(Box::new(LiquidConfig::<D>::from_scene(scene)?))
}

impl<const D: usize> LiquidConfig<D> {
    /// The memory of the neighbour storage for `n_fluid` fluid particles,
    /// each with the neighbours of a particle inside a full lattice
    /// support (an upper bound, for the memory guard): `dfsph`'s rows
    /// ([`Pairs::row_bytes`] a pair; each fluid pair stored once, each
    /// fluid-wall pair once: at most a full support per fluid particle,
    /// all of it walls at worst) and the walls' transposed rows
    /// ([`Pairs::WALL_ROW_BYTES`]), at most one per pair; `wcsph`'s
    /// neighbour list, an index per neighbour within the 5 % skin (1.16x
    /// the pairs) for the fluid's rows, and the walls' rows (their fluid
    /// neighbours), at most as many.
    fn pair_bytes(&self, n_fluid: usize) -> u64 {
        let kernel = FixedKernel::new(self.kernel, D, self.h_ratio * self.dx);
        let full = lattice::lattice_neighbours::<D>(&kernel, self.dx) as u64 - 1;
        if matches!(self.pressure, Pressure::Dfsph(_)) {
            n_fluid as u64 * full * (Pairs::row_bytes(D) + Pairs::WALL_ROW_BYTES)
        } else {
            n_fluid as u64 * full * size_of::<u32>() as u64 * 116 / 100 * 2
        }
    }

    /// Validates `[params]`, `[method]`, the time section and the fields.
    pub fn from_scene(scene: &Scene) -> Result<Self, SceneError> {
        let errors = Errors::default();
        let solver = if D == 2 { "sph2d" } else { "sph3d" };
        let p = TableReader::new("params", &scene.params, &errors);
        let preset = match scene.preset.as_str() {
            "dam_break" => {
                let a = p.f64("a", 1.0, Bound::Within(1e-3, 1e3));
                let depth = if D == 3 {
                    p.f64("depth", a, Bound::Within(1e-3, 1e3))
                } else {
                    a
                };
                Some(Preset::DamBreak { a, depth })
            }
            "hydrostatic_tank" => Some(Preset::HydrostaticTank {
                depth: p.f64("depth", 1.0, Bound::Within(1e-3, 1e3)),
                width: p.f64("width", 1.0, Bound::Within(1e-3, 1e3)),
                ramp: p.f64("ramp_time", 0.0, Bound::NonNegative),
            }),
            "taylor_green" if D == 2 => Some(Preset::TaylorGreen {
                re: p.f64("re", 100.0, Bound::Within(1.0, 1e5)),
            }),
            "poiseuille" if D == 2 => Some(Preset::Poiseuille {
                width: p.f64("width", 1.0, Bound::Within(1e-3, 1e3)),
                u_max: p.f64("u_max", 1.0, Bound::Within(1e-6, 1e3)),
                re: p.f64("re", 1.0, Bound::Within(1e-3, 1e3)),
            }),
            other => {
                let valid: Vec<&str> = PRESETS
                    .iter()
                    .copied()
                    .filter(|p| D == 2 || matches!(*p, "dam_break" | "hydrostatic_tank"))
                    .collect();
                errors.push(
                    "preset",
                    format!(
                        "unknown preset \"{other}\" for {solver}; expected one of {}",
                        valid.join(", ")
                    ),
                );
                None
            }
        };
        let free_surface = preset.as_ref().is_some_and(Preset::has_gravity);
        let rho0 = p.f64("rho0", 1000.0, Bound::Positive);
        let g = if free_surface {
            p.f64("g", 9.81, Bound::Positive)
        } else {
            0.0
        };
        let nu_param = if free_surface {
            p.f64("nu", 1e-6, Bound::NonNegative)
        } else {
            0.0
        };
        p.finish();
        let m = TableReader::new("method", &scene.method, &errors);
        let dfsph = m.choice("pressure", "wcsph", PRESSURES) == "dfsph";
        let (others, name) = if dfsph {
            (WCSPH_KEYS, "wcsph")
        } else {
            (DFSPH_KEYS, "dfsph")
        };
        for key in others {
            if m.has(key) {
                m.error(key, format!("used only by method.pressure = \"{name}\""));
            }
        }
        let kname = m.choice("kernel", "wendland_c2", KernelKind::NAMES);
        let kernel = KernelKind::from_name(&kname).unwrap_or(KernelKind::WendlandC2);
        let tank = matches!(preset, Some(Preset::HydrostaticTank { .. }));
        let h_default = tank
            .then(|| tank_h_ratio(kernel, D))
            .flatten()
            .unwrap_or(default_h_ratio(D));
        let h_ratio = m.f64("h_ratio", h_default, Bound::Within(1.0, 2.5));
        let v_max = preset.as_ref().map_or(1.0, |p| p.v_max(g));
        let c0 = m.f64("c0", 10.0 * v_max, Bound::Positive);
        if !dfsph && c0 < 10.0 * v_max * (1.0 - 1e-9) {
            m.error(
                "c0",
                format!("must be >= 10 times the largest expected speed {v_max:.4}, got {c0}"),
            );
        }
        let cfl = m.f64(
            "cfl",
            if dfsph { 0.3 } else { 0.25 },
            Bound::Within(1e-3, 1.0),
        );
        let alpha_default = if free_surface { 0.02 } else { 0.0 };
        // Taylor-Green (50x50, t = 2, peak speed over exact): Lind et al.'s
        // A = 2 shifts too little where the local speed is small, at the
        // stagnation points, and the lattice clumps there (0.74 already at
        // t = 0.3). With the fields corrected for the shift, a larger A
        // costs no dissipation, but the correction is first order, and
        // the second-order remainder -(dr . grad)^2 v / 2 = +k^2 |dr|^2 v / 2
        // amplifies the mode: A = 10 gives 0.971 (too little shifting,
        // some clumping), A = 20 1.006, A = 50 1.098 (dr ~ 0.07 dx per step).
        let tg = matches!(preset, Some(Preset::TaylorGreen { .. }));
        let shift_default = if tg { 20.0 } else { 2.0 };
        let alpha = m.f64("alpha", alpha_default, Bound::Within(0.0, 1.0));
        let delta = if dfsph {
            0.0
        } else if m.bool("density_diffusion", true) {
            m.f64("delta", 0.1, Bound::Within(0.0, 1.0))
        } else {
            0.0
        };
        let shifting = if dfsph {
            0.0
        } else if m.bool("shifting", true) {
            m.f64(
                "shifting_coefficient",
                shift_default,
                Bound::Within(0.0, 100.0),
            )
        } else {
            0.0
        };
        let background_pressure = if free_surface || dfsph {
            0.0
        } else {
            m.f64("background_pressure", 0.0, Bound::NonNegative)
        };
        let max_density_error = m.f64("max_density_error", 0.1, Bound::Within(1e-4, 1.0));
        // A dfsph choice that exists only under a free surface: its value
        // (`defaults` for the tank and for the flows), or None with an
        // error naming `key` if a preset without one sets it.
        let free_surface_choice = |key: &str, names: &[&str], defaults: [&str; 2], why: &str| {
            if free_surface {
                Some(m.choice(key, defaults[usize::from(!tank)], names))
            } else {
                if m.has(key) {
                    m.error(
                        key,
                        format!("used only by presets with a free surface (gravity){why}"),
                    );
                }
                None
            }
        };
        let pressure = if dfsph {
            Pressure::Dfsph(Settings {
                density_tolerance: m.f64(
                    "density_tolerance",
                    if tank { TANK_DENSITY_TOLERANCE } else { 5e-4 },
                    Bound::Within(1e-7, 0.1),
                ),
                divergence_tolerance: m.opt_f64("divergence_tolerance", Bound::Within(1e-7, 1e3)),
                max_iterations: m.usize("max_iterations", 100, 2, 100_000),
                max_divergence_iterations: m.usize("max_divergence_iterations", 100, 1, 100_000),
                iteration: dfsph::Iteration::default(),
                spectrum: dfsph::spectral_bounds::<D>(&FixedKernel::new(kernel, D, h_ratio), 1.0),
                surface: free_surface_choice(
                    "surface_density",
                    SurfaceDensity::NAMES,
                    ["continuity", "summation"],
                    "",
                )
                .map_or(SurfaceDensity::Summation, |n| {
                    SurfaceDensity::from_name(&n).unwrap_or_default()
                }),
                residual: free_surface_choice(
                    "residual",
                    dfsph::Residual::NAMES,
                    ["absolute", "compression"],
                    "; without one the residual is absolute",
                )
                .map_or(dfsph::Residual::Absolute, |n| {
                    dfsph::Residual::from_name(&n).unwrap_or_default()
                }),
            })
        } else {
            Pressure::Wcsph
        };
        m.finish();
        check_time_section(scene, &errors, solver);
        let fields = select_fields(
            scene.output.fields.as_ref(),
            FIELDS,
            &["u", "v", "rho", "p"],
            &errors,
        );
        if D == 2 && fields.iter().any(|f| f == "w") {
            errors.push("output.fields", "\"w\" exists in sph3d only");
        }
        let dx = scene.h.unwrap_or(0.02);
        let layers = (kernel.support() * h_ratio).ceil() as usize;
        if let Some(pr) = &preset {
            let scale = match pr {
                Preset::DamBreak { a, .. } => *a,
                Preset::HydrostaticTank { depth, width, .. } => depth.min(*width),
                Preset::TaylorGreen { .. } => 1.0,
                Preset::Poiseuille { width, .. } => *width,
            };
            if dx > scale / 8.0 || dx < scale / 2000.0 {
                errors.push(
                    "resolution.h",
                    format!(
                        "must be in [{:e}, {:e}] for this preset, got {dx}",
                        scale / 2000.0,
                        scale / 8.0
                    ),
                );
            }
            if let Preset::TaylorGreen { .. } = pr {
                if dx * kernel.support() * h_ratio * 1.05 * 3.0 > 1.0 {
                    errors.push(
                        "resolution.h",
                        format!("too coarse for a periodic box: {dx}"),
                    );
                }
            }
        }
        let nu = preset.as_ref().map_or(0.0, |p| p.nu(nu_param));
        let config = preset.map(|preset| LiquidConfig {
            preset,
            dx,
            kernel,
            h_ratio,
            rho0,
            g,
            nu,
            pressure,
            c0,
            cfl,
            alpha,
            delta,
            shifting,
            max_density_error,
            background_pressure,
            layers,
            integrator: scene.time.integrator,
            fields,
        });
        errors
            .into_result(config)
            .map(|c| c.expect("a preset when there is no error"))
    }

    fn gravity(&self, t: f64) -> [f64; D] {
        let mut g = [0.0; D];
        g[1] = -self.g * self.preset.gravity_factor(t);
        g[0] += self.preset.body_force();
        g
    }

    fn tait_b(&self) -> f64 {
        self.rho0 * self.c0 * self.c0 / GAMMA
    }
}

impl<const D: usize> Configured for LiquidConfig<D> {
    fn fields(&self) -> &[String] {
        &self.fields
    }

    fn estimate(&self) -> Estimate {
        let l: Layout<D> = self.preset.layout(self.dx, self.layers);
        let n = l.fluid.len() + l.walls.len();
        let dfsph = matches!(self.pressure, Pressure::Dfsph(_));
        Estimate {
            particles: n,
            // dfsph adds its factor, two pressures, increment, rate,
            // velocity change and flag.
            state_bytes: n as u64
                * (8 * (6 * D as u64 + 8) + if dfsph { 8 * (5 + D as u64) + 1 } else { 0 })
                + self.pair_bytes(l.fluid.len()),
        }
    }

    fn build(self: Box<Self>) -> Box<dyn Solver> {
        Box::new(Liquid::<D>::new(*self))
    }
}

/// Height of a fluid particle of a hydrostatic column of depth `surface`
/// (uncompressed lattice height `y`) once the column is compressed by its
/// weight under the Tait equation, the bottom held at 0: the mass above
/// the particle gives it `p = rho0 g (surface - y)`, its density
/// `rho(p)` follows, and its layer is `rho0 / rho` of the lattice spacing
/// thick, so that every particle's volume `m / rho` is the volume it
/// occupies (a uniform lattice with the hydrostatic densities would not
/// be: its particles would carry 0.5 % too little volume at the bottom
/// of a tank at c0 = 10 sqrt(2 g H), and the column would start 1-2 % of
/// g out of balance). `k = rho0 g / B`:
/// `Y = 7 / (6 k) ((1 + k surface)^(6/7) - (1 + k (surface - y))^(6/7))`.
fn compressed_height(y: f64, surface: f64, k: f64) -> f64 {
    let e = (GAMMA - 1.0) / GAMMA;
    let f = |d: f64| (1.0 + k * d.max(0.0)).powf(e);
    GAMMA / ((GAMMA - 1.0) * k) * (f(surface) - f(surface - y))
}

/// The liquid state, structures of arrays (fluid and wall particles share
/// the arrays; `kind` is 1 for walls).
pub struct Liquid<const D: usize> {
    config: LiquidConfig<D>,
    layout_lo: [f64; D],
    layout_hi: [f64; D],
    periodic: [bool; D],
    inner_lo: [f64; D],
    inner_hi: [f64; D],
    kernel: FixedKernel,
    t: f64,
    mass: f64,
    /// The lattice's gradient moment at the particle volume `m / rho0`
    /// ([`lattice::lattice_gradient_sum`] times it): the factor by which
    /// the particles' gradient of a linear pressure misses the exact one.
    /// `dfsph` reports its solves' pressure times it (the one whose exact
    /// gradient the particles feel); `wcsph` divides its pressure force by
    /// it.
    gradient_moment: f64,
    pos: [Vec<f64>; D],
    vel: [Vec<f64>; D],
    rho: Vec<f64>,
    p: Vec<f64>,
    kind: Vec<u32>,
    id: Vec<u32>,
    // Scratch.
    vw: [Vec<f64>; D],
    p_all: Vec<f64>,
    rho_all: Vec<f64>,
    /// Hydrostatic densities of the density diffusion (empty when unused).
    rho_h: Vec<f64>,
    acc: Vec<[f64; D]>,
    drho: Vec<f64>,
    qpos: [Vec<f64>; D],
    qvel: [Vec<f64>; D],
    qrho: Vec<f64>,
    shift: Vec<[f64; D]>,
    scratch: Vec<f64>,
    scratch_u32: Vec<u32>,
    cells: CellList<D>,
    /// `dfsph`: the walls' cells (same grid, sorted once).
    wall_cells: CellList<D>,
    nl: NeighbourList,
    a_max: f64,
    /// `dfsph`: the 99th percentile of `k = p / rho` of the density solve
    /// over the fluid (m^2/s^2), whose square root is the speed of its
    /// pressure time-step limit.
    k_p99: f64,
    /// `dfsph`: the fewest neighbours (self included) of a particle in the
    /// divergence solve, 60 % of a full lattice support's.
    min_neighbours: usize,
    last_dt: f64,
    dt_limit: &'static str,
    n_fluid: usize,
    /// `dfsph`: its buffers (empty for `wcsph`) and the last step's solves.
    df: Buffers<D>,
    /// `dfsph`: the pairs inside the support with their kernel values.
    pairs: Pairs,
    report: SolveReport,
    /// Seconds spent in each stage of [`Liquid::stage_seconds`].
    timings: [f64; 6],
}

/// Stage names of `wcsph` (neighbours: sort + lists; pressure: equation
/// of state + wall extrapolation; rates: density and forces; integration:
/// updates + shifting).
const WCSPH_STAGES: [&str; 4] = ["neighbours", "pressure", "rates", "integration"];
/// Stage names of `dfsph` (densities: `rho` and `alpha`; non-pressure:
/// no-slip wall velocities and the viscous forces).
const DFSPH_STAGES: [&str; 6] = [
    "neighbours",
    "densities",
    "non-pressure",
    "density solve",
    "divergence solve",
    "integration",
];

impl<const D: usize> Liquid<D> {
    /// Lays out the particles of `config` in hydrostatic equilibrium (or
    /// with the preset's initial flow).
    pub fn new(config: LiquidConfig<D>) -> Self {
        let layout: Layout<D> = config.preset.layout(config.dx, config.layers);
        let h = config.h_ratio * config.dx;
        let kernel = FixedKernel::new(config.kernel, D, h);
        let n = layout.fluid.len() + layout.walls.len();
        let dfsph = matches!(config.pressure, Pressure::Dfsph(_));
        let mut kappa = Vec::with_capacity(if dfsph { n } else { 0 });
        let mut pos: [Vec<f64>; D] = std::array::from_fn(|_| Vec::with_capacity(n));
        let mut vel: [Vec<f64>; D] = std::array::from_fn(|_| Vec::with_capacity(n));
        let mut rho = Vec::with_capacity(n);
        let mut kind = Vec::with_capacity(n);
        let b = config.tait_b();
        let rho_of_p = |p: f64| config.rho0 * (p / b + 1.0).max(1e-6).powf(1.0 / GAMMA);
        for (k, list) in [&layout.fluid, &layout.walls].into_iter().enumerate() {
            for x in list {
                let v = if k == 0 {
                    config.preset.velocity(x)
                } else {
                    [0.0; D]
                };
                let mut p = config.preset.pressure(x, config.rho0);
                let mut x = *x;
                if let Some(surface) = config.preset.surface() {
                    p += config.rho0 * config.g * (surface - x[1]).max(0.0);
                    if !dfsph {
                        // Walls too: their extrapolated densities follow the
                        // fluid's, and their volumes m / rho_w must as well.
                        let y = x[1].min(surface);
                        x[1] = compressed_height(y, surface, config.rho0 * config.g / b)
                            + (x[1] - surface).max(0.0);
                    }
                }
                for a in 0..D {
                    pos[a].push(x[a]);
                    vel[a].push(v[a]);
                }
                if dfsph {
                    // Summation densities follow the sort; k = p / rho warm-starts.
                    rho.push(config.rho0);
                    kappa.push(p / config.rho0);
                } else {
                    rho.push(rho_of_p(p));
                }
                kind.push(k as u32);
            }
        }
        let radius = kernel.radius() * 1.05;
        // wcsph: cells of half the search radius (reach 2: 3.7 candidates
        // per neighbour in 3D instead of 6.4) while they hold a few
        // particles (from 2.5 spacings; below, the half cells hold about
        // one particle and the runs' overhead wins), or of the radius
        // where a periodic axis is too short for that. dfsph: cells of the
        // radius, whose ~10-20 particles share the candidates that
        // [`Pairs::build`] gathers once per cell and trims to the cell's
        // box. Its build on the 3D dam break (1e4 fluid particles, 2
        // threads) took 2.8 and 5.5 ms at reach 1 against 5.9 and 7.7 at
        // reach 2 at radii of 2.1 and 2.7 spacings (15.4 against 27 ms at
        // 5e4, 2.1 spacings).
        let reach = if radius >= 2.5 * config.dx && !dfsph {
            2
        } else {
            1
        };
        let cells = CellList::with_reach(layout.lo, layout.hi, radius, layout.periodic, reach)
            .or_else(|_| CellList::new(layout.lo, layout.hi, radius, layout.periodic))
            .unwrap_or_else(|_| {
                CellList::new(
                    layout.lo,
                    layout.hi,
                    (layout.hi[0] - layout.lo[0]) / 3.0,
                    layout.periodic,
                )
                .expect("a valid box")
            });
        let zeros = || vec![0.0; n];
        // dfsph: the particle volume is that of the summation density of a
        // full lattice, so that the initial lattice is at rest density.
        let mass = if dfsph {
            config.rho0 / lattice::lattice_kernel_sum::<D>(&kernel, config.dx)
        } else {
            config.rho0 * config.dx.powi(D as i32)
        };
        let gradient_moment =
            lattice::lattice_gradient_sum::<D>(&kernel, config.dx) * mass / config.rho0;
        let mut df = if dfsph {
            Buffers::new(n)
        } else {
            Buffers::default()
        };
        if dfsph {
            df.kappa = kappa;
            if let Pressure::Dfsph(set) = config.pressure {
                if set.surface == SurfaceDensity::Continuity {
                    // The fluid starts at rest density.
                    df.rho_continuity = vec![config.rho0; n];
                    df.dry = vec![false; n];
                }
            }
        }
        let mut s = Liquid {
            layout_lo: layout.lo,
            periodic: layout.periodic,
            layout_hi: layout.hi,
            inner_lo: layout.inner_lo,
            inner_hi: layout.inner_hi,
            kernel,
            t: 0.0,
            mass,
            gradient_moment,
            pos,
            vel,
            p: zeros(),
            rho,
            id: (0..n as u32).collect(),
            kind,
            vw: std::array::from_fn(|_| zeros()),
            p_all: zeros(),
            rho_all: zeros(),
            rho_h: Vec::new(),
            acc: vec![[0.0; D]; n],
            drho: zeros(),
            qpos: std::array::from_fn(|_| zeros()),
            qvel: std::array::from_fn(|_| zeros()),
            qrho: zeros(),
            shift: vec![[0.0; D]; n],
            scratch: Vec::with_capacity(n),
            scratch_u32: Vec::with_capacity(n),
            wall_cells: cells.clone(),
            cells,
            nl: NeighbourList::default(),
            a_max: 0.0,
            k_p99: 0.0,
            min_neighbours: (0.6 * lattice::lattice_neighbours::<D>(&kernel, config.dx) as f64)
                .ceil() as usize,
            last_dt: 0.0,
            n_fluid: layout.fluid.len(),
            df,
            pairs: Pairs::default(),
            report: SolveReport::default(),
            timings: [0.0; 6],
            dt_limit: if dfsph { "cfl" } else { "acoustic" },
            config,
        };
        if dfsph {
            s.sort_walls();
        }
        s.sort_and_search();
        if dfsph {
            s.dfsph_densities();
            s.dfsph_forces();
            s.dfsph_pressure_field();
            s.k_p99 = s.dfsph_k_p99();
        } else {
            s.evaluate();
        }
        s
    }

    fn is_dfsph(&self) -> bool {
        matches!(self.config.pressure, Pressure::Dfsph(_))
    }

    fn dfsph_physics(&self) -> dfsph::Physics<D> {
        let free_surface = self.config.preset.has_gravity();
        let (surface, residual) = match self.config.pressure {
            Pressure::Dfsph(set) => (set.surface, set.residual),
            Pressure::Wcsph => (SurfaceDensity::Summation, dfsph::Residual::Absolute),
        };
        dfsph::Physics {
            m: self.mass,
            rho0: self.config.rho0,
            nu: self.config.nu,
            alpha: self.config.alpha,
            c_av: self.config.c0,
            g: self.config.gravity(self.t),
            free_surface,
            surface,
            residual,
            min_neighbours: self.min_neighbours,
            n_fluid: self.n_fluid,
        }
    }

    /// `dfsph`: summation densities, factors and interior flags. One sweep
    /// over the pairs.
    fn dfsph_densities(&mut self) {
        let t0 = std::time::Instant::now();
        let ph = self.dfsph_physics();
        let g = Geometry {
            pos: &self.pos,
            pairs: &self.pairs,
            cells: &self.cells,
            kernel: self.kernel,
        };
        dfsph::densities_and_factors(&g, &ph, &mut self.rho, &mut self.df);
        self.timings[1] += t0.elapsed().as_secs_f64();
    }

    /// `dfsph`: the no-slip wall velocities and the non-pressure
    /// accelerations of the current state (for the next step).
    fn dfsph_forces(&mut self) {
        let t0 = std::time::Instant::now();
        let ph = self.dfsph_physics();
        let g = Geometry {
            pos: &self.pos,
            pairs: &self.pairs,
            cells: &self.cells,
            kernel: self.kernel,
        };
        if ph.viscous() {
            dfsph::wall_velocity(&g, &self.vel, &mut self.vw);
        }
        self.a_max = dfsph::non_pressure(
            &g,
            &ph,
            &self.vel,
            &self.vw,
            (&self.rho, &self.df.inv_rho),
            (&mut self.acc, &mut self.df.scatter),
        );
        self.timings[2] += t0.elapsed().as_secs_f64();
    }

    /// `dfsph`: the 99th percentile of the density solve's `k` over the
    /// fluid (the maximum is single particles' spikes, about twice the
    /// hydrostatic `g H` on the tank). O(fluid) selection in the scratch.
    fn dfsph_k_p99(&mut self) -> f64 {
        // Negative `k` (no free surface) counts as 0: a limit only where
        // the percentile is a positive pressure.
        let k = self.df.kappa[..self.n_fluid].iter().map(|k| k.max(0.0));
        percentile_abs(k, 0.99, &mut self.scratch)
    }

    /// `dfsph`: `p = rho (k + kv)`, the pressure of both solves.
    fn dfsph_pressure_field(&mut self) {
        let (k, kv) = (&self.df.kappa, &self.df.kappa_v);
        let rho = &self.rho;
        self.p
            .par_iter_mut()
            .enumerate()
            .with_min_len(LIGHT_PASS_MIN_LEN)
            .for_each(|(i, p)| *p = rho[i] * (k[i] + kv[i]));
    }

    /// One `dfsph` step (module doc of [`super::dfsph`]).
    fn step_dfsph(&mut self, dt: f64, set: Settings) {
        let t0 = std::time::Instant::now();
        // The fluid is the first n_fluid particles (the walls are static).
        let nf = self.n_fluid;
        for ax in 0..D {
            let acc = &self.acc;
            self.vel[ax][..nf]
                .par_iter_mut()
                .enumerate()
                .with_min_len(LIGHT_PASS_MIN_LEN)
                .for_each(|(i, v)| *v += dt * acc[i][ax]);
        }
        let t1 = std::time::Instant::now();
        self.timings[5] += t1.duration_since(t0).as_secs_f64();
        let ph = self.dfsph_physics();
        let g = Geometry {
            pos: &self.pos,
            pairs: &self.pairs,
            cells: &self.cells,
            kernel: self.kernel,
        };
        let (iterations, density_error) =
            dfsph::solve_density(&g, &ph, &set, &self.rho, dt, &mut self.df, &mut self.vel);
        self.k_p99 = self.dfsph_k_p99();
        let t2 = std::time::Instant::now();
        self.timings[3] += t2.duration_since(t1).as_secs_f64();
        for ax in 0..D {
            let v = &self.vel[ax];
            self.pos[ax][..nf]
                .par_iter_mut()
                .enumerate()
                .with_min_len(LIGHT_PASS_MIN_LEN)
                .for_each(|(i, x)| *x += dt * v[i]);
        }
        self.t += dt;
        self.last_dt = dt;
        let t3 = std::time::Instant::now();
        self.timings[5] += t3.duration_since(t2).as_secs_f64();
        self.sort_and_search();
        self.timings[0] += t3.elapsed().as_secs_f64();
        self.dfsph_densities();
        let t4 = std::time::Instant::now();
        let ph = self.dfsph_physics();
        let g = Geometry {
            pos: &self.pos,
            pairs: &self.pairs,
            cells: &self.cells,
            kernel: self.kernel,
        };
        let (divergence_iterations, divergence_error) =
            dfsph::solve_divergence(&g, &ph, &set, &self.rho, dt, &mut self.df, &mut self.vel);
        self.timings[4] += t4.elapsed().as_secs_f64();
        self.report = SolveReport {
            iterations,
            density_error,
            divergence_iterations,
            divergence_error,
        };
        self.dfsph_forces();
        self.dfsph_pressure_field();
    }

    /// Relative density errors of the fluid: `rho / rho0 - 1` for `wcsph`;
    /// for `dfsph` its compression `max(rho / rho0 - 1, 0)` (a summation
    /// density is short of `rho0` at a free surface by construction, and the
    /// solve lets such particles expand).
    fn density_errors(&self) -> impl Iterator<Item = f64> + '_ {
        let (rho0, dfsph) = (self.config.rho0, self.is_dfsph());
        self.fluid().map(move |i| {
            let e = self.rho[i] / rho0 - 1.0;
            if dfsph {
                e.max(0.0)
            } else {
                e
            }
        })
    }

    /// Sorts the particles by cell, permutes every array, rebuilds the
    /// neighbour lists (radius: kernel support, plus a 5 % skin for wcsph).
    /// Cost O(N) for the sort, O(N k) for the lists.
    fn sort_and_search(&mut self) {
        if self.is_dfsph() {
            self.sort_and_search_dfsph();
            return;
        }
        // Periodic axes: wrap positions back into the box.
        for a in 0..D {
            if self.cells_periodic(a) {
                let (lo, len) = (self.layout_lo[a], self.layout_hi[a] - self.layout_lo[a]);
                self.pos[a]
                    .par_iter_mut()
                    .for_each(|x| *x = lo + (*x - lo).rem_euclid(len));
            }
        }
        // No sum reads a pair of two wall particles (static, their values
        // come from the fluid): a split sort leaves them out of the lists.
        self.cells.sort_split(&self.pos, &self.kind);
        let s = &mut self.scratch;
        for a in 0..D {
            self.cells.permute(&mut self.pos[a], s);
            self.cells.permute(&mut self.vel[a], s);
        }
        self.cells.permute(&mut self.rho, s);
        self.cells.permute(&mut self.kind, &mut self.scratch_u32);
        self.cells.permute(&mut self.id, &mut self.scratch_u32);
        // The arrays are in cell order now: no second sort.
        self.cells.adopt_order();
        // The particles move through the stages: a 5 % skin.
        self.nl
            .build(&self.cells, &self.pos, self.kernel.radius() * 1.05);
    }

    /// `dfsph`: the fluid (the first `n_fluid` particles) sorted by cell
    /// and permuted, the walls (static, sorted once in [`Liquid::new`])
    /// left in place, then the pairs of the fluid's rows and the active
    /// walls' rows ([`Pairs::build`]), at the positions of the step (no
    /// skin). Cost O(fluid) for the sort, O(pairs + walls) for the rows.
    fn sort_and_search_dfsph(&mut self) {
        let nf = self.n_fluid;
        for a in 0..D {
            if self.cells_periodic(a) {
                let (lo, len) = (self.layout_lo[a], self.layout_hi[a] - self.layout_lo[a]);
                self.pos[a][..nf]
                    .par_iter_mut()
                    .for_each(|x| *x = lo + (*x - lo).rem_euclid(len));
            }
        }
        self.cells
            .sort_slices(std::array::from_fn(|a| &self.pos[a][..nf]));
        let s = &mut self.scratch;
        for a in 0..D {
            self.cells.permute_prefix(&mut self.pos[a], s);
            self.cells.permute_prefix(&mut self.vel[a], s);
        }
        self.cells.permute_prefix(&mut self.rho, s);
        self.cells
            .permute_prefix(&mut self.id, &mut self.scratch_u32);
        self.df.permute(&self.cells, s);
        self.cells.adopt_order();
        self.pairs
            .build(&self.pos, nf, &self.cells, &self.wall_cells, self.kernel);
        let ph = self.dfsph_physics();
        if ph.holds_surface() {
            let g = Geometry {
                pos: &self.pos,
                pairs: &self.pairs,
                cells: &self.cells,
                kernel: self.kernel,
            };
            let near = dfsph::DRY_WALL_DISTANCE * self.config.dx;
            dfsph::dry_walls(&g, &ph, near, &mut self.df);
            self.pairs.drop_walls(nf, &self.df.dry);
        }
    }

    /// `dfsph`: sorts the walls (the particles from `n_fluid` on) by cell,
    /// once: they are static. Cost O(walls).
    fn sort_walls(&mut self) {
        let nf = self.n_fluid;
        self.wall_cells = self.cells.clone();
        self.wall_cells
            .sort_slices(std::array::from_fn(|a| &self.pos[a][nf..]));
        let w = &self.wall_cells;
        let s = &mut self.scratch;
        for a in 0..D {
            w.permute_prefix(&mut self.pos[a][nf..], s);
            w.permute_prefix(&mut self.vel[a][nf..], s);
        }
        w.permute_prefix(&mut self.rho[nf..], s);
        w.permute_prefix(&mut self.kind[nf..], &mut self.scratch_u32);
        w.permute_prefix(&mut self.id[nf..], &mut self.scratch_u32);
        self.df.permute_walls(w, nf, s);
        self.wall_cells.adopt_order();
    }

    fn cells_periodic(&self, a: usize) -> bool {
        self.periodic[a]
    }

    /// Equation of state, wall extrapolation, rates. Cost: two sweeps over
    /// the pairs (walls, fluid).
    fn evaluate(&mut self) {
        let t0 = std::time::Instant::now();
        let b = self.config.tait_b();
        let rho0 = self.config.rho0;
        let pb = self.config.background_pressure;
        self.p
            .par_iter_mut()
            .zip(self.rho.par_iter())
            .for_each(|(p, r)| *p = b * ((r / rho0).powi(GAMMA as i32) - 1.0) + pb);
        let g = self.config.gravity(self.t);
        let inp = WallInputs {
            pos: &self.pos,
            vel: &self.vel,
            rho: &self.rho,
            p: &self.p,
            kind: &self.kind,
            nl: &self.nl,
            cells: &self.cells,
            kernel: self.kernel,
            g,
        };
        extrapolate(
            &inp,
            &mut self.p_all,
            &mut self.rho_all,
            &mut self.vw,
            |p| rho0 * (p / b + 1.0).max(1e-6).powf(1.0 / GAMMA),
        );
        let ph = self.physics();
        if ph.hydrostatic {
            let h_ref = self.config.preset.rest_surface().unwrap_or(0.0);
            let gy = -g[1];
            self.rho_h.resize(self.rho.len(), 0.0);
            let y = &self.pos[1];
            self.rho_h
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, r)| *r = hydrostatic_density(rho0, b, gy, h_ref, y[i]));
        }
        let t1 = std::time::Instant::now();
        self.timings[1] += t1.duration_since(t0).as_secs_f64();
        let st = State {
            pos: &self.pos,
            vel: &self.vel,
            vw: &self.vw,
            rho: &self.rho_all,
            p: &self.p_all,
            rho_h: &self.rho_h,
            kind: &self.kind,
            nl: &self.nl,
            cells: &self.cells,
            kernel: self.kernel,
        };
        self.a_max = rates(&st, &ph, &mut self.acc, &mut self.drho);
        self.timings[2] += t1.elapsed().as_secs_f64();
    }

    /// Seconds spent so far in each stage, by name: for `wcsph`
    /// neighbours, pressure (equation of state and wall extrapolation),
    /// rates (density and forces), integration; for `dfsph` neighbours,
    /// densities (and factors), non-pressure forces, density solve,
    /// divergence solve, integration.
    pub fn stage_seconds(&self) -> Vec<(&'static str, f64)> {
        let names: &[&'static str] = if self.is_dfsph() {
            &DFSPH_STAGES
        } else {
            &WCSPH_STAGES
        };
        names.iter().copied().zip(self.timings).collect()
    }

    /// The last `dfsph` step's solves (zeros for `wcsph`).
    pub fn solve_report(&self) -> SolveReport {
        self.report
    }

    fn physics(&self) -> Physics<D> {
        Physics {
            m: self.mass,
            rho0: self.config.rho0,
            c0: self.config.c0,
            nu: self.config.nu,
            alpha: self.config.alpha,
            delta: self.config.delta,
            g: self.config.gravity(self.t),
            hydrostatic: self.config.preset.rest_surface().is_some(),
            free_surface: self.config.preset.has_gravity(),
            pressure_gradient_scale: 1.0 / self.gradient_moment,
        }
    }

    fn fluid(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.rho.len()).filter(|&i| self.kind[i] == 0)
    }

    /// Largest fluid speed.
    pub fn max_speed(&self) -> f64 {
        (0..self.rho.len())
            .into_par_iter()
            .filter(|&i| self.kind[i] == 0)
            .map(|i| (0..D).map(|a| self.vel[a][i].powi(2)).sum::<f64>())
            .reduce(|| 0.0, f64::max)
            .sqrt()
    }

    /// `(y, p)` of every fluid particle (pressure from the equation of state).
    pub fn pressure_profile(&self) -> Vec<(f64, f64)> {
        self.fluid()
            .map(|i| self.pos[1][i])
            .zip(self.fluid_pressure())
            .collect()
    }

    /// The reported pressure of the fluid particles, in the order of
    /// [`Self::fluid`]: the equation of state's for `wcsph`, for `dfsph`
    /// the solves' `rho (k + kv)` filtered by [`dfsph::reported_pressure`]
    /// and scaled by the lattice's gradient moment (`gradient_moment`).
    fn fluid_pressure(&self) -> Vec<f64> {
        if self.is_dfsph() {
            let g = Geometry {
                pos: &self.pos,
                pairs: &self.pairs,
                cells: &self.cells,
                kernel: self.kernel,
            };
            let mut p = dfsph::reported_pressure(&g, &self.p);
            p.iter_mut().for_each(|v| *v *= self.gradient_moment);
            p
        } else {
            self.fluid().map(|i| self.p[i]).collect()
        }
    }

    /// `(x, y, vx, vy, ...)` of the fluid: positions and velocities.
    pub fn fluid_state(&self) -> Vec<([f64; D], [f64; D])> {
        self.fluid()
            .map(|i| {
                (
                    std::array::from_fn(|a| self.pos[a][i]),
                    std::array::from_fn(|a| self.vel[a][i]),
                )
            })
            .collect()
    }

    /// Front position: the largest x of the fluid particles.
    pub fn front(&self) -> f64 {
        self.fluid()
            .map(|i| self.pos[0][i])
            .fold(f64::NEG_INFINITY, f64::max)
    }

    fn limits(&self) -> [(f64, &'static str); 4] {
        let h = self.kernel.h();
        let vmax = self.max_speed();
        // dfsph: a CFL on the pressure's speed sqrt(p / rho) (of the 99th
        // percentile of `k = p / rho`). The pressure force stiffens the
        // lattice displacements that keep the density, which the solves
        // do not see, into modes of frequency about sqrt(p / rho) / h
        // (the shear analysis of [`lattice::lattice_shear_stiffness`]), and
        // the explicit step must resolve them. A tank at rest, bounded
        // before only by the force limit, ran at sqrt(p / rho) dt / h =
        // 0.9-1.3: its column bounced in a growing two-step cycle (3D at
        // h/dx = 1.3, H/dx = 20: failed at t = 0.45 with 15 % compression
        // at the 99th percentile; 2D at H/dx = 40: pressure 9-11 % off
        // from t = 3.4). [`PRESSURE_COURANT`] for the margin. A dam break
        // is bound by it only while its largest speed is below `cfl /
        // PRESSURE_COURANT` (0.4) times sqrt(p / rho): its first steps.
        let pressure = if self.is_dfsph() && self.k_p99 > 0.0 {
            PRESSURE_COURANT * h / self.k_p99.sqrt()
        } else {
            f64::INFINITY
        };
        let acoustic = if self.is_dfsph() {
            // Velocity CFL; a fluid at rest is bounded by the force limit
            // or, without forces, by 1 % of the preset's speed scale.
            let floor = 0.01 * self.config.preset.v_max(self.config.g);
            self.config.cfl * h / vmax.max(floor)
        } else {
            self.config.cfl * h / (self.config.c0 + vmax)
        };
        let viscous = if self.config.nu > 0.0 {
            0.125 * h * h / self.config.nu
        } else {
            f64::INFINITY
        };
        // At least the preset's full body force (gravity after its ramp):
        // a step that starts while the ramp is near zero must not outlast
        // the force that builds up during it.
        let body: f64 = self
            .config
            .gravity(f64::INFINITY)
            .iter()
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt();
        let a = self.a_max.max(body);
        let force = if a > 0.0 {
            0.25 * (h / a).sqrt()
        } else {
            f64::INFINITY
        };
        [
            (acoustic, if self.is_dfsph() { "cfl" } else { "acoustic" }),
            (viscous, "viscous"),
            (force, "force"),
            (pressure, "pressure"),
        ]
    }
}

impl<const D: usize> Solver for Liquid<D> {
    fn time(&self) -> f64 {
        self.t
    }

    fn n_particles(&self) -> usize {
        self.rho.len()
    }

    fn stable_dt(&self) -> f64 {
        self.limits()
            .iter()
            .map(|l| l.0)
            .fold(f64::INFINITY, f64::min)
    }

    /// Cost per step: one sort and neighbour build, then per stage one wall
    /// sweep and one rate sweep over the pairs, then one shifting sweep.
    fn step(&mut self, dt: f64) {
        let lim = self.limits();
        self.dt_limit = lim
            .iter()
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map_or("acoustic", |l| l.1);
        if let Pressure::Dfsph(set) = self.config.pressure {
            self.step_dfsph(dt, set);
            return;
        }
        let t0 = std::time::Instant::now();
        self.sort_and_search();
        self.timings[0] += t0.elapsed().as_secs_f64();
        for st in self.config.integrator.stages() {
            self.evaluate();
            let t1 = std::time::Instant::now();
            let (a, b) = (st.a, st.b);
            let kind = &self.kind;
            for ax in 0..D {
                let acc = &self.acc;
                self.vel[ax]
                    .par_iter_mut()
                    .zip(self.qvel[ax].par_iter_mut())
                    .enumerate()
                    .for_each(|(i, (y, q))| {
                        if kind[i] == 0 {
                            *q = a * *q + dt * acc[i][ax];
                            *y += b * *q;
                        }
                    });
            }
            // Positions use the velocities of the stage's state (stored in vw for fluid).
            for ax in 0..D {
                let v = &self.vw[ax];
                self.pos[ax]
                    .par_iter_mut()
                    .zip(self.qpos[ax].par_iter_mut())
                    .enumerate()
                    .for_each(|(i, (y, q))| {
                        if kind[i] == 0 {
                            *q = a * *q + dt * v[i];
                            *y += b * *q;
                        }
                    });
            }
            let dr = &self.drho;
            self.rho
                .par_iter_mut()
                .zip(self.qrho.par_iter_mut())
                .enumerate()
                .for_each(|(i, (y, q))| {
                    if kind[i] == 0 {
                        *q = a * *q + dt * dr[i];
                        *y += b * *q;
                    }
                });
            self.timings[3] += t1.elapsed().as_secs_f64();
        }
        let t1 = std::time::Instant::now();
        self.t += dt;
        self.last_dt = dt;
        if self.config.shifting > 0.0 {
            // The end-of-step densities of the fluid (walls keep their
            // extrapolated ones) for the density gradient.
            let kind = &self.kind;
            self.rho_all
                .par_iter_mut()
                .zip(self.rho.par_iter())
                .enumerate()
                .for_each(|(i, (ra, r))| {
                    if kind[i] == 0 {
                        *ra = *r;
                    }
                });
            let st = State {
                pos: &self.pos,
                vel: &self.vel,
                vw: &self.vw,
                rho: &self.rho_all,
                p: &self.p_all,
                rho_h: &self.rho_h,
                kind: &self.kind,
                nl: &self.nl,
                cells: &self.cells,
                kernel: self.kernel,
            };
            // acc and drho are free until the next step's first evaluation.
            shifting(
                &st,
                &self.physics(),
                self.config.shifting,
                dt,
                self.config.dx,
                &mut self.shift,
                &mut self.acc,
                &mut self.drho,
            );
            for ax in 0..D {
                let (sh, dv) = (&self.shift, &self.acc);
                self.pos[ax]
                    .par_iter_mut()
                    .zip(self.vel[ax].par_iter_mut())
                    .enumerate()
                    .for_each(|(i, (x, v))| {
                        *x += sh[i][ax];
                        *v += dv[i][ax];
                    });
            }
            let dr = &self.drho;
            self.rho
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, r)| *r += dr[i]);
        }
        let b = self.config.tait_b();
        let rho0 = self.config.rho0;
        let pb = self.config.background_pressure;
        self.p
            .par_iter_mut()
            .zip(self.rho.par_iter())
            .for_each(|(p, r)| *p = b * ((r / rho0).powi(GAMMA as i32) - 1.0) + pb);
        self.timings[3] += t1.elapsed().as_secs_f64();
    }

    fn snapshot(&self, fields: &[String]) -> Frame {
        let fluid: Vec<usize> = self.fluid().collect();
        let pick = |v: &Vec<f64>| fluid.iter().map(|&i| v[i]).collect::<Vec<f64>>();
        let fields = fields
            .iter()
            .map(|name| {
                let v = match name.as_str() {
                    "u" => pick(&self.vel[0]),
                    "v" => pick(&self.vel[1]),
                    "w" => pick(&self.vel[D - 1]),
                    "rho" => pick(&self.rho),
                    "p" => self.fluid_pressure(),
                    "speed" => fluid
                        .iter()
                        .map(|&i| (0..D).map(|a| self.vel[a][i].powi(2)).sum::<f64>().sqrt())
                        .collect(),
                    "id" => fluid.iter().map(|&i| self.id[i] as f64).collect(),
                    other => unreachable!("field {other} was validated"),
                };
                (name.clone(), v)
            })
            .collect();
        Frame {
            t: self.t,
            dim: D,
            positions: (0..D).map(|a| pick(&self.pos[a])).collect(),
            fields,
            grids: Vec::new(),
        }
    }

    fn diagnostics(&self) -> Diagnostics {
        let mut d = Diagnostics::default();
        let n = self.n_fluid as f64;
        let ke: f64 = self
            .fluid()
            .map(|i| 0.5 * self.mass * (0..D).map(|a| self.vel[a][i].powi(2)).sum::<f64>())
            .sum();
        let mean = self.density_errors().map(f64::abs).sum::<f64>() / n.max(1.0);
        let mut scratch = Vec::new();
        let p99 = percentile_abs(self.density_errors(), 0.99, &mut scratch);
        d.num("mass", self.mass * self.fluid().count() as f64)
            .num("kinetic_energy", ke)
            .num("max_speed", self.max_speed())
            .num("density_error_mean", mean)
            .num("density_error_p99", p99)
            .text("dt_limit", self.dt_limit);
        if self.is_dfsph() {
            let r = self.report;
            d.count("iterations", r.iterations as u64)
                .count("divergence_iterations", r.divergence_iterations as u64)
                .num("density_solve_error", r.density_error)
                .num("divergence_error", r.divergence_error);
        } else {
            d.num("c0", self.config.c0);
        }
        if let Preset::DamBreak { .. } = self.config.preset {
            d.num("front", self.front());
        }
        if let Preset::TaylorGreen { re } = self.config.preset {
            let decay = (-8.0 * std::f64::consts::PI.powi(2) * self.t / re).exp();
            d.num("velocity_decay", self.max_speed())
                .num("velocity_decay_exact", decay);
            d.num("error_l2", (self.max_speed() - decay).abs() / decay);
        }
        d
    }

    fn check(&self) -> Result<(), Failure> {
        let bad = (0..self.rho.len()).into_par_iter().find_any(|&i| {
            !(self.rho[i].is_finite()
                && (0..D).all(|a| self.pos[a][i].is_finite() && self.vel[a][i].is_finite()))
        });
        if let Some(i) = bad {
            return Err(Failure {
                check: "non_finite",
                detail: format!(
                    "particle {} has a non-finite position, velocity or density at t = {:.6}",
                    self.id[i], self.t
                ),
            });
        }
        let tol = 0.5 * self.config.dx;
        let outside = (0..self.rho.len()).into_par_iter().find_any(|&i| {
            self.kind[i] == 0
                && (0..D).any(|a| {
                    let x = self.pos[a][i];
                    let top_open = a == 1 && self.config.preset.has_gravity();
                    x < self.inner_lo[a] - tol || (!top_open && x > self.inner_hi[a] + tol)
                })
        });
        if let Some(i) = outside {
            let x: Vec<String> = (0..D).map(|a| format!("{:.4}", self.pos[a][i])).collect();
            return Err(Failure {
                check: "left_tank",
                detail: format!(
                    "fluid particle {} at ({}) crossed a wall at t = {:.6}",
                    self.id[i],
                    x.join(", "),
                    self.t
                ),
            });
        }
        let mut scratch = Vec::new();
        let p99 = percentile_abs(self.density_errors(), 0.99, &mut scratch);
        if p99 > self.config.max_density_error {
            return Err(Failure {
                check: "density_error",
                detail: format!(
                    "99th percentile density error {p99:.4} > {} at t = {:.6}",
                    self.config.max_density_error, self.t
                ),
            });
        }
        let limit = self.stable_dt();
        if self.last_dt > 3.0 * limit {
            return Err(Failure {
                check: "cfl",
                detail: format!(
                    "dt {:e} is {:.1} times the stable limit {limit:e}",
                    self.last_dt,
                    self.last_dt / limit
                ),
            });
        }
        Ok(())
    }
}

/// Martin & Moyce (1952) surge-front points `(T = t sqrt(2 g / a), Z / a)`.
pub const MARTIN_MOYCE: [(f64, f64); 5] = [
    (0.832, 1.217),
    (1.219, 1.474),
    (1.997, 2.292),
    (2.547, 2.995),
    (3.345, 4.134),
];

/// Mean relative deviation of a front history `(t, x_front)` from the
/// Martin & Moyce points (linear interpolation in time).
pub fn martin_moyce_deviation(history: &[(f64, f64)], a: f64, g: f64) -> f64 {
    let scale = (2.0 * g / a).sqrt();
    let mut sum = 0.0;
    for (tt, z) in MARTIN_MOYCE {
        let t = tt / scale;
        let k = history
            .iter()
            .position(|h| h.0 >= t)
            .unwrap_or(history.len() - 1)
            .max(1);
        let (t0, x0) = history[k - 1];
        let (t1, x1) = history[k];
        let x = if t1 > t0 {
            x0 + (x1 - x0) * (t - t0) / (t1 - t0)
        } else {
            x1
        };
        sum += ((x / a) - z).abs() / z;
    }
    sum / MARTIN_MOYCE.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solvers::driver::{run, Outcome, Plan};
    use std::sync::atomic::AtomicBool;

    fn scene(solver: &str, preset: &str, h: f64, end: f64, extra: &str) -> Scene {
        Scene::parse(&format!(
            "name = \"t\"\nsolver = \"{solver}\"\npreset = \"{preset}\"\n[resolution]\nh = {h}\n[time]\nend = {end}\n{extra}"
        ))
        .unwrap()
    }

    fn run_to<const D: usize>(s: &mut Liquid<D>, times: Vec<f64>) -> Vec<(Frame, Diagnostics)> {
        let plan = Plan {
            frame_times: times,
            dt: None,
            fields: vec!["p".into()],
        };
        let mut frames = Vec::new();
        let r = run(s, &plan, &mut frames, &AtomicBool::new(false), &mut |_| {}).unwrap();
        assert_eq!(r.outcome, Outcome::Completed, "{:?}", r.outcome);
        frames
    }

    /// The height of the free surface the particles represent: the depth
    /// of the fluid's mass at rest density over the tank's cross-section,
    /// `M / (rho0 W)`, each particle standing for the volume `m / rho0`.
    /// For `wcsph` (`m = rho0 dx^D`) this is the depth H, with the top
    /// particle layer half a spacing below it; for `dfsph` (`m` from the
    /// lattice's summation density) 0.5 % less at h/dx = 1.5.
    fn represented_surface<const D: usize>(s: &Liquid<D>) -> f64 {
        let area: f64 = (0..D)
            .filter(|&a| a != 1)
            .map(|a| s.inner_hi[a] - s.inner_lo[a])
            .product();
        s.mass * s.n_fluid as f64 / (s.config.rho0 * area)
    }

    /// Largest deviation of the layer-mean pressure (layers of one spacing)
    /// from rho0 g (H_s - y), relative to rho0 g H_s, with H_s the surface
    /// the particles represent ([`represented_surface`]), over the layers
    /// deeper than 2 h below it; and the per-particle largest deviation.
    fn hydrostatic_error<const D: usize>(s: &Liquid<D>) -> (f64, f64) {
        let rho0g = s.config.rho0 * s.config.g;
        let depth = represented_surface(s);
        let margin = 2.0 * s.kernel.h();
        let dx = s.config.dx;
        let nb = (depth / dx).ceil() as usize + 2;
        let mut sum = vec![(0.0, 0usize); nb];
        let mut worst: f64 = 0.0;
        for (y, p) in s.pressure_profile() {
            if y < depth - margin && y > 0.0 {
                let e = p - rho0g * (depth - y);
                worst = worst.max(e.abs() / (rho0g * depth));
                let b = &mut sum[((y / dx) as usize).min(nb - 1)];
                b.0 += e;
                b.1 += 1;
            }
        }
        let layer = sum
            .iter()
            .filter(|b| b.1 > 0)
            .map(|b| (b.0 / b.1 as f64).abs() / (rho0g * depth))
            .fold(0.0, f64::max);
        (layer, worst)
    }

    /// Runs a tank of depth 1 at H/dx = 20 to `end` with frames every
    /// 0.25; returns the largest layer-mean pressure error over the
    /// frames from t = 0.5 on, and the final state.
    fn tank_pressure_error(method: &str, end: f64) -> (f64, Liquid<2>, Vec<Diagnostics>) {
        let sc = scene("sph2d", "hydrostatic_tank", 0.05, end, method);
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        let mut worst: f64 = 0.0;
        let mut frames = Vec::new();
        let mut t = 0.0;
        while t < end - 1e-9 {
            t += 0.25;
            frames.push(run_to(&mut s, vec![0.0, t]).pop().unwrap().1);
            if t >= 0.5 - 1e-9 {
                worst = worst.max(hydrostatic_error(&s).0);
            }
        }
        (worst, s, frames)
    }

    #[test]
    fn hydrostatic_tank_pressure_follows_depth() {
        let (err, s, _) = tank_pressure_error("", 1.0);
        let (_, single) = hydrostatic_error(&s);
        let v = s.max_speed() / (9.81f64).sqrt();
        eprintln!(
            "hydrostatic tank 2D wcsph H/dx = 20: layer-mean pressure error {err:.4} of rho0 g H (worst frame of t = 0.5-1; single particles {single:.4} at t = 1), surface {:.4}, max speed {v:.2e} sqrt(gH)",
            represented_surface(&s)
        );
        // Measured 0.0026 at H/dx = 20, at the preset's h/dx = 1.39 with
        // the pressure force over the lattice's gradient moment (`wcsph`
        // module doc); without that factor 0.0097 at 1.40 (moment 0.9905)
        // and 0.0023 at 1.5 (0.0026 with the dry walls above the surface
        // in the sums; 0.0252 at h/dx = 1.3, where the moment is 0.974 and
        // the column needed a 2.6 % steeper gradient: the "free-surface
        // offset" was that). The issue's bound: 1 %.
        assert!(
            err < 0.01,
            "layer-mean pressure deviates from rho0 g (H - y) by {err:.4} of rho0 g H"
        );
    }

    /// Max speed / sqrt(g H) of a tank of depth 1 at H/dx = `1 / h`, frames
    /// every 0.25 to `end` from the hydrostatic start.
    fn tank_speed_history(method: &str, h: f64, end: f64) -> Vec<f64> {
        tank_run::<2>(method, h, end).0
    }

    /// [`tank_speed_history`] in `D` dimensions, with the final state.
    fn tank_run<const D: usize>(method: &str, h: f64, end: f64) -> (Vec<f64>, Liquid<D>) {
        let solver = if D == 2 { "sph2d" } else { "sph3d" };
        let sc = scene(solver, "hydrostatic_tank", h, end, method);
        let mut s = Liquid::<D>::new(LiquidConfig::<D>::from_scene(&sc).unwrap());
        let frames = run_to(
            &mut s,
            (0..=(end / 0.25).round() as usize)
                .map(|k| k as f64 * 0.25)
                .collect(),
        );
        let hist: Vec<f64> = frames
            .iter()
            .map(|f| f.1.get("max_speed").unwrap() / (9.81f64).sqrt())
            .collect();
        let shown: Vec<String> = hist.iter().map(|v| format!("{v:.2e}")).collect();
        eprintln!(
            "tank {D}D {method:?} H/dx = {}: max speed / sqrt(gH) every 0.25: {}",
            1.0 / h,
            shown.join(" ")
        );
        (hist, s)
    }

    /// Asserts the settling target on `hist` (frames every 0.25): below
    /// 1e-3 sqrt(g H) from t = 0.5 on.
    fn assert_at_rest(hist: &[f64]) {
        for (k, v) in hist.iter().enumerate().skip(2) {
            assert!(
                *v < 1e-3,
                "max speed {v:.2e} sqrt(gH) at t = {} after settling",
                k as f64 * 0.25
            );
        }
    }

    /// The issue's settling target: below 1e-3 sqrt(g H) in every frame
    /// from t = 0.5 to 2, at H/dx = 20 (the preset's h/dx = 1.39 under
    /// wcsph, [`tank_h_ratio`]). Measured: 5.8e-4 at t = 0.25 (the start's
    /// transient), then 0.26, 0.16, 0.17, 0.07, 0.13, 0.12, 0.10 e-3. At h/dx = 1.5 (the
    /// general default, before the preset had its own) 1.5e-3 at t = 0.25,
    /// then 0.2-0.5e-3 to t = 2. It was 2.8e-3 at t = 0.5 and 3.3e-3 at
    /// t = 2 while the dry walls above the surface stayed in the sums (the
    /// module doc of `wcsph`): their suction drove a pair of cells along
    /// the side walls.
    #[test]
    fn hydrostatic_tank_particles_stay_at_rest() {
        assert_at_rest(&tank_speed_history("", 0.05, 2.0));
    }

    /// The same target over a longer window and at twice and four times
    /// the resolution. Measured, in 1e-3 sqrt(g H): at H/dx = 20 at most 0.26
    /// over t = 0.5-6, 0.03-0.07 over t = 4-6 (to t = 10: 0.012 at the end);
    /// at H/dx = 40 at most 0.11 over t = 0.5-3 (to t = 5: 0.025-0.09 at
    /// the end); at H/dx = 80 at most 0.07 over t = 0.5-1.5 (not run here:
    /// it would take three times the rest of this test).
    ///
    /// At h/dx = 1.5 a mode of the whole column grew from the settled
    /// state, at about 2.2/s at H/dx = 20 (in 1e-3 sqrt(g H) every 0.25
    /// from t = 2.25: 0.60, 1.08, 1.89, 3.19, 4.74, 5.27, 5.06, 5.26,
    /// saturating near 5e-3) and sooner and faster at H/dx = 40 (0.46 at t
    /// = 1, 2.01 at 1.25, 7.5 at 1.5); unchanged with half the time step
    /// and with the midpoint integrator (the semi-discrete scheme grows,
    /// not the time stepping), with density diffusion and shifting off,
    /// and with the tank half or twice as wide. It is the shear
    /// instability of the square lattice under a positive pressure
    /// ([`lattice::lattice_shear_stiffness`]): the equation of state
    /// stiffens only the displacements that change the density, and for
    /// Wendland C2 at h/dx = 1.5 some that keep it have a negative
    /// stiffness, growing at `sqrt(2 p m |M| / rho^2)`, which scales as
    /// `sqrt(g (H - y)) / dx` (2.2/s at H/dx = 20, 5.5/s at 40, as
    /// measured). The most unstable is a shear of columns 4.5 spacings
    /// long along x, uniform in depth: the pattern seen (pairs of columns
    /// sliding up and down against each other). At h/dx = 2.0, also a
    /// stable lattice, the tank stays at rest too, but its start's
    /// transient is 4x larger (6.5e-3 at t = 0.25, 1.3e-3 at t = 1) and a
    /// step costs about 1.8x the pairs.
    #[test]
    fn hydrostatic_tank_particles_stay_at_rest_longer_and_finer() {
        assert_at_rest(&tank_speed_history("", 0.05, 6.0));
        assert_at_rest(&tank_speed_history("", 0.025, 3.0));
    }

    /// The 3D tank under wcsph at H/dx = 10 (the preset's h/dx = 1.42,
    /// [`tank_h_ratio`]): at rest from t = 0.5 to 2 and its layer-mean
    /// pressure within 1 % of rho0 g (H - y). Measured, in 1e-3 sqrt(g H) every 0.25: 2.54 at t
    /// = 0.25 (the start), then 0.76, 0.64, 0.48, 0.63, 0.47, 0.22, 0.44;
    /// the pressure 0.28 % off at t = 2 (to t = 3: 0.21-0.29e-3, 0.26 %). At h/dx =
    /// 1.3 (the general 3D default, an unstable lattice) the speed grew
    /// from t = 1 (in 1e-3 sqrt(g H) every 0.25 from t = 0.75: 0.39, 1.11,
    /// 3.19, 8.91, 22.4, 47.9 at t = 2), the pressure 1.8 % off at t = 3;
    /// at H/dx = 20 from t = 0.75 to 5-7.6e-2 at t = 1-1.25, the pressure
    /// 2.2 % off at t = 2, against 2.6-4.8e-4 and 0.26 % at 1.42.
    #[test]
    fn hydrostatic_tank_3d_particles_stay_at_rest() {
        assert_tank_at_rest::<3>("", 0.1, 2.0);
    }

    /// Runs [`tank_run`] and asserts the settling target ([`assert_at_rest`])
    /// and the layer-mean pressure of the final state within 1 % of rho0 g
    /// (H - y).
    fn assert_tank_at_rest<const D: usize>(method: &str, h: f64, end: f64) {
        let (hist, s) = tank_run::<D>(method, h, end);
        let (err, _) = hydrostatic_error(&s);
        eprintln!(
            "{D}D tank H/dx = {}: layer-mean pressure error {err:.4} of rho0 g H at t = {end}",
            1.0 / h
        );
        assert_at_rest(&hist);
        assert!(err < 0.01, "pressure {:.2} % off", 100.0 * err);
    }

    /// The preset's ratios of [`tank_h_ratio`] are stable lattices and the
    /// general defaults ([`default_h_ratio`]) are not, for Wendland C2; the
    /// cubic spline has no stable ratio in 3D over 1.0-2.5. Measured
    /// (shear stiffness over `sum_j |F_j|`): Wendland C2 +2.8e-6 at 1.39 in
    /// 2D (-4.1e-3 at 1.5), +6.4e-5 at 1.42 in 3D (-3.4e-2 at 1.3); cubic
    /// spline +5.7e-5 at 1.2 in 2D (-8.6e-2 at 1.5), at best -1.6e-3 in 3D.
    #[test]
    fn tank_ratios_are_stable_lattices() {
        let stiffness = |kind, d: usize, r: f64| match d {
            2 => lattice::lattice_shear_stiffness::<2>(&FixedKernel::new(kind, 2, r), 1.0),
            _ => lattice::lattice_shear_stiffness::<3>(&FixedKernel::new(kind, 3, r), 1.0),
        };
        let mut shown = Vec::new();
        for kind in [KernelKind::WendlandC2, KernelKind::CubicSpline] {
            for d in [2, 3] {
                let general = stiffness(kind, d, default_h_ratio(d));
                match tank_h_ratio(kind, d) {
                    Some(r) => {
                        let s = stiffness(kind, d, r);
                        shown.push(format!(
                            "{kind:?} {d}D {r}: {s:+.1e}, at {}: {general:+.1e}",
                            default_h_ratio(d)
                        ));
                        assert!(s > -1e-5, "{kind:?} {d}D h/dx = {r}: stiffness {s:e}");
                        if kind == KernelKind::WendlandC2 {
                            assert!(general < -1e-3, "{kind:?} {d}D default: {general:e}");
                        }
                    }
                    None => {
                        let best = (0..=30)
                            .map(|k| stiffness(kind, d, 1.0 + 0.05 * k as f64))
                            .fold(f64::NEG_INFINITY, f64::max);
                        shown.push(format!("{kind:?} {d}D: none, best {best:+.1e}"));
                        assert!(best < -1e-3, "{kind:?} {d}D: a stable ratio ({best:e})");
                    }
                }
            }
        }
        eprintln!("lattice shear stiffness: {}", shown.join("; "));
    }

    /// The dry walls of the 2D tank's hydrostatic start
    /// ([`dfsph::dry_walls`]) are exactly the active walls above the free
    /// surface, and the densities of the fluid ([`dfsph::densities_and_factors`]
    /// after [`Pairs::drop_walls`]) are the brute-force kernel sums over the
    /// fluid and the walls that are not dry, at least the continuity
    /// density of the start (`rho0`) at the free surface: the top row
    /// holds `rho0`, not the 75 % of a full kernel sum it has.
    #[test]
    fn dfsph_dry_walls_are_above_the_surface_and_out_of_the_sums() {
        let sc = scene("sph2d", "hydrostatic_tank", 0.05, 1.0, DFSPH);
        let s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        let (nf, dx, rho0) = (s.n_fluid, s.config.dx, s.config.rho0);
        let top = (0..nf).map(|i| s.pos[1][i]).fold(f64::MIN, f64::max);
        let support = 2.0 * s.kernel.h();
        let n = s.pos[0].len();
        let dist =
            |i: usize, j: usize| (s.pos[0][i] - s.pos[0][j]).hypot(s.pos[1][i] - s.pos[1][j]);
        let mut dry = 0;
        for b in nf..n {
            let active = (0..nf).any(|f| dist(b, f) < support);
            let above = s.pos[1][b] > top + 0.75 * dx;
            assert_eq!(
                s.df.dry[b],
                active && above,
                "wall at {:?}",
                [s.pos[0][b] / dx, s.pos[1][b] / dx]
            );
            dry += usize::from(s.df.dry[b]);
        }
        assert!(dry > 0, "no dry wall");
        let (mut worst, mut top_row, mut held) = (0.0f64, f64::MAX, 0);
        for i in 0..nf {
            let (mut sum, mut grad) = (0.0, [0.0; 2]);
            for j in (0..n).filter(|&j| !s.df.dry[j]) {
                let r = dist(i, j);
                let (w, f) = s.kernel.w_and_grad(r);
                sum += s.mass * w;
                for (a, g) in grad.iter_mut().enumerate() {
                    *g += s.mass / rho0 * f * (s.pos[a][i] - s.pos[a][j]);
                }
            }
            let surface = s.kernel.h() * grad[0].hypot(grad[1]) > dfsph::SURFACE_GRADIENT;
            held += usize::from(surface && sum < rho0);
            let expect = if surface { sum.max(rho0) } else { sum };
            worst = worst.max((s.rho[i] - expect).abs() / rho0);
            if s.pos[1][i] > top - 0.5 * dx {
                top_row = top_row.min(sum / rho0);
            }
        }
        eprintln!("dry walls: {dry}; densities off the brute-force sums by {worst:.1e} rho0; top row's kernel sum {top_row:.3} rho0; {held} particles held at rho0");
        assert!(worst < 1e-6, "densities off by {worst:.1e} rho0");
        assert!(top_row < 0.8, "top row's kernel sum {top_row:.3} rho0");
        assert_eq!(held, 2 * 20, "the top two rows are held");
    }

    /// The fields `dfsph` keeps between steps (the warm starts `k`, `kv`
    /// and the continuity density) follow their particles through the
    /// fluid's cell sort: tagged with the particles' ids, then the
    /// particles moved by up to half a spacing and sorted again.
    #[test]
    fn dfsph_kept_fields_follow_the_cell_sort() {
        let sc = scene(
            "sph2d",
            "dam_break",
            1.0 / 16.0,
            0.1,
            "[method]\npressure = \"dfsph\"\nsurface_density = \"continuity\"",
        );
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        run_to(&mut s, vec![0.0, 0.1]);
        let (nf, dx) = (s.n_fluid, s.config.dx);
        let before: Vec<u32> = s.id[..nf].to_vec();
        for i in 0..nf {
            let id = s.id[i] as f64;
            s.df.kappa[i] = id;
            s.df.kappa_v[i] = id + 0.5;
            s.df.rho_continuity[i] = id + 0.25;
            s.pos[0][i] += 0.5 * dx * (1.7 * id).sin();
            s.pos[1][i] += 0.5 * dx * (2.3 * id).cos();
        }
        s.sort_and_search();
        let moved = (0..nf).filter(|&i| s.id[i] != before[i]).count();
        assert!(
            moved > nf / 4,
            "only {moved} of {nf} particles changed place"
        );
        for i in 0..nf {
            let id = s.id[i] as f64;
            assert_eq!(s.df.kappa[i], id, "k of particle {i}");
            assert_eq!(s.df.kappa_v[i], id + 0.5, "kv of particle {i}");
            assert_eq!(
                s.df.rho_continuity[i],
                id + 0.25,
                "continuity density of particle {i}"
            );
        }
    }

    /// The 3D tank (H/dx = 20, the preset's h/dx = 1.42) at the density
    /// tolerance 1e-5 to t = 1: it completes and its layer-mean pressure
    /// stays within 1 % of rho0 g (H_s - y). Measured 0.64, 0.37, 0.49,
    /// 0.47 % at t = 0.25, 0.5, 0.75, 1. Before the preset's own ratio and
    /// surface density (h/dx = 1.3, 18308 particles), and before the pressure
    /// limit of the time step ([`PRESSURE_COURANT`]) the column bounced in
    /// a growing two-step cycle from t = 0.2 and the run failed its density
    /// check at t = 0.45 (15 % compression at the 99th percentile).
    /// At 1.3 it was 1.21, 1.15, 0.75, 0.56 % (the 3D lattice's gradient
    /// moment is 0.970 there), the particles at 2-7e-2 sqrt(g H), the
    /// square lattice rearranging.
    #[test]
    fn dfsph_hydrostatic_tank_3d_keeps_its_pressure() {
        let sc = scene("sph3d", "hydrostatic_tank", 0.05, 1.0, DFSPH_TANK_TIGHT);
        let mut s = Liquid::<3>::new(LiquidConfig::<3>::from_scene(&sc).unwrap());
        let mut errs = Vec::new();
        for t in [0.25, 0.5, 0.75, 1.0] {
            run_to(&mut s, vec![0.0, t]);
            errs.push(hydrostatic_error(&s).0);
        }
        eprintln!("dfsph 3D tank H/dx = 20: layer-mean pressure error at t = 0.25-1: {errs:.4?}, dt limit {:?}", s.dt_limit);
        for (k, e) in errs.iter().enumerate() {
            assert!(
                *e < 0.01,
                "pressure {:.2} % off at t = {}",
                100.0 * e,
                0.25 * (k + 1) as f64
            );
        }
    }

    /// A tank whose gravity ramps up from zero (`params.ramp_time`, the
    /// start of Adami et al. 2012): the first step, taken at zero gravity,
    /// must not outlast the force that builds up during it. Before the
    /// time step's force limit had a floor at the preset's full gravity,
    /// dfsph's first step here took the whole frame (0.25 s, 3.8x the
    /// limit at its end) and the run failed its stability check. The ramp
    /// did not bring dfsph to rest: 0.5-2.8e-2 sqrt(g H) over t = 1-4
    /// (before the pressure limit of the time step).
    #[test]
    fn dfsph_tank_with_gravity_ramp_keeps_its_time_step() {
        let sc = scene(
            "sph2d",
            "hydrostatic_tank",
            0.05,
            0.5,
            "[params]\nramp_time = 1.0\n[method]\npressure = \"dfsph\"\nh_ratio = 2.0",
        );
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        run_to(&mut s, vec![0.0, 0.25, 0.5]);
        let force = 0.25 * (s.kernel.h() / 9.81).sqrt();
        assert!(s.stable_dt() <= force * (1.0 + 1e-12));
        assert!(s.last_dt <= force * (1.0 + 1e-12), "last dt {}", s.last_dt);
    }

    /// The same target for dfsph, at the preset's defaults (Wendland C2 at
    /// h/dx = 1.39 ([`tank_h_ratio`]), the surface density
    /// [`SurfaceDensity::Continuity`], the density tolerance
    /// [`TANK_DENSITY_TOLERANCE`], the dry walls left out,
    /// [`dfsph::dry_walls`]): below 1e-3 sqrt(g H) from t = 0.5 to 6 at
    /// H/dx = 20, and at H/dx = 40 to t = 3 at the density tolerance 1e-6.
    /// Measured, in 1e-3 sqrt(g H) every 0.25 from t = 0.25: at H/dx = 20
    /// 0.37, 0.63, 0.73, 0.46, 0.44, 0.57, 0.90, 0.74, 0.68, 0.94, then
    /// 0.70-0.81 to t = 6, the pressure 0.72 % off at t = 6; at H/dx = 40
    /// (1e-6) 0.12, 0.17, 0.31, 0.50, 0.24, 0.27, 0.32, 0.26, 0.38, 0.36,
    /// 0.63, 0.61 (0.70 % off at t = 3), at 1e-5 there 2-7e-3. With the
    /// pairs in the order of the reach-2 cells (the same kernel values,
    /// summed in another order) H/dx = 20 stayed below 0.86 to t = 12:
    /// the solve's slack makes the history chaotic at this level.
    ///
    /// Each of the three is needed. With the summation density at the
    /// surface (Bender & Koschier's) the two rows under the surface, whose
    /// lattice kernel sums are 74.8 % and 98.1 % of a full one, get no
    /// pressure and fall into the rows below: by t = 2 the top two have
    /// merged into one row of twice the density, and the square lattice
    /// rearranges in bursts (1-3.9e-2 over t = 0.25-6; before the dry walls
    /// 1.2e-2 at t = 2, and below 1e-3 only from t = 17.5 to 32 at h/dx =
    /// 1.5). With the continuity density but the dry walls in the sums, the
    /// top corners were pushed down and away from the side walls (0.11 dx
    /// by t = 0.25) and started the tank's sloshing wave (period 1.1 s,
    /// 1-4e-3 over t = 0.25-6, barely damped: a physical wave of an
    /// inviscid fluid). Without the dry walls but without the continuity
    /// density, a top-corner particle crossed the side wall at t = 0.95.
    /// At h/dx = 1.5 (the general 2D default, an unstable lattice) the
    /// shear of columns of the wcsph tank grew from t = 2.5 (to 6e-3 at
    /// t = 3.25). At the density tolerance 1e-4 the solve's slack pumped
    /// the column to 5-12e-3; at 1e-6 it stays below 2.5e-4 at H/dx = 20.
    #[test]
    fn dfsph_hydrostatic_tank_particles_stay_at_rest() {
        assert_tank_at_rest::<2>(DFSPH, 0.05, 6.0);
        assert_tank_at_rest::<2>(DFSPH_TANK_FINE, 0.025, 3.0);
    }

    /// The 3D tank under dfsph at H/dx = 10 (the preset's h/dx = 1.42) at
    /// the density tolerance 1e-6: at rest from t = 0.5 to 2 and its
    /// layer-mean pressure within 1 %. Measured, in 1e-3 sqrt(g H) every
    /// 0.25 from t = 0.25: 0.92, 0.42, 0.29, 0.30, 0.36, 0.33, 0.42, 0.30;
    /// the pressure 0.51 % off at t = 2. At the preset's 1e-5: 1.04, 1.01,
    /// 0.86, 0.77, 0.40, 0.37, 0.53, 0.70 (0.55 %).
    #[test]
    fn dfsph_hydrostatic_tank_3d_particles_stay_at_rest() {
        assert_tank_at_rest::<3>(DFSPH_TANK_FINE, 0.1, 2.0);
    }

    fn dam_history<const D: usize>(
        solver: &str,
        h: f64,
        end: f64,
    ) -> (Liquid<D>, Vec<(f64, f64)>, f64) {
        let sc = scene(
            solver,
            "dam_break",
            h,
            end,
            if solver == "sph3d" {
                "[params]\ndepth = 0.5"
            } else {
                ""
            },
        );
        let mut s = Liquid::<D>::new(LiquidConfig::<D>::from_scene(&sc).unwrap());
        let m0 = s.diagnostics().get("mass").unwrap();
        let times: Vec<f64> = (0..=(end / 0.02).round() as usize)
            .map(|k| k as f64 * 0.02)
            .collect();
        let frames = run_to(&mut s, times);
        let hist = frames
            .iter()
            .map(|(f, d)| (f.t, d.get("front").unwrap()))
            .collect();
        (s, hist, m0)
    }

    #[test]
    fn dam_break_2d_stays_in_the_tank_and_conserves_mass() {
        let (s, hist, m0) = dam_history::<2>("sph2d", 1.0 / 16.0, 0.8);
        let m1 = s.diagnostics().get("mass").unwrap();
        assert_eq!(m0, m1, "mass changed: {m0} -> {m1}");
        // The guard (left_tank) would have failed the run otherwise; check again.
        assert!(s.check().is_ok());
        let dev = martin_moyce_deviation(&hist, 1.0, 9.81);
        eprintln!(
            "dam break 2D a/16: Martin & Moyce mean deviation {:.1}%",
            100.0 * dev
        );
        // Measured 6.2 % (6.0 % without the pressure force's lattice
        // factor, 5.8 % with the dry walls above the column in the
        // sums, 7.3 % at h/dx = 1.3); dfsph: dfsph_dam_break_2d.
        // The issue's bound: 8 %.
        assert!(
            dev < 0.08,
            "front deviates from Martin & Moyce by {:.1}% on average",
            100.0 * dev
        );
    }

    #[test]
    fn dam_break_3d_runs_and_stays_in_the_tank() {
        let (s, hist, m0) = dam_history::<3>("sph3d", 1.0 / 8.0, 0.2);
        assert_eq!(m0, s.diagnostics().get("mass").unwrap());
        let front = hist.last().unwrap().1;
        eprintln!(
            "dam break 3D a/8: {} particles, front {front:.3} at t = 0.2 (Martin & Moyce ~1.26)",
            s.n_particles()
        );
        assert!(front > 1.05 && front < 1.6, "front {front} at t = 0.2");
    }

    /// Largest deviation of u(y) from 4 u_max y (L - y) / L^2, over u_max.
    fn poiseuille_error(method: &str) -> f64 {
        let sc = scene(
            "sph2d",
            "poiseuille",
            0.05,
            1.0,
            &format!("[method]\n{method}"),
        );
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        run_to(&mut s, vec![0.0, 1.0]);
        s.fluid_state()
            .iter()
            .map(|(x, v)| (v[0] - 4.0 * x[1] * (1.0 - x[1])).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn poiseuille_profile_is_parabolic() {
        let cubic = poiseuille_error("kernel = \"cubic_spline\"");
        eprintln!("Poiseuille L/dx = 20, t = 1 (e^-pi^2 = 5e-5 of the transient left): cubic spline max error {cubic:.4} u_max");
        assert!(
            cubic < 0.01,
            "cubic spline profile off the parabola by {cubic:.4} u_max"
        );
    }

    /// Peak speed over its exact decay exp(-8 pi^2 t / Re) at t = 2 on 50x50.
    fn taylor_green_ratio(method: &str) -> f64 {
        let sc = scene(
            "sph2d",
            "taylor_green",
            0.02,
            2.0,
            &format!("[method]\n{method}"),
        );
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        run_to(&mut s, vec![0.0, 2.0]);
        let d = s.diagnostics();
        d.get("velocity_decay").unwrap() / d.get("velocity_decay_exact").unwrap()
    }

    /// The issue's target with the remedies on (density diffusion, and
    /// shifting with the carried fields corrected): peak speed / exact at
    /// t = 2 measured 1.006 (kinetic energy 0.997 of exact; 1.0135 without
    /// the pressure force's lattice factor, `wcsph` module doc). It was 0.854
    /// with h/dx = 1.3, uncorrected shifting at A = 50 and Morris's
    /// 0.01 h^2 in the viscous term; the order of the causes, one
    /// ingredient at a time: h/dx 1.3 -> 1.5 (0.854 -> 1.030: at 1.3 the
    /// lattice clumps and the noise dissipates), then the Taylor correction
    /// of the shifted fields and no regularisation of the viscous term
    /// (1.030 -> 1.098: the correction removes the shift's velocity
    /// diffusion, and the regularisation had weakened the viscosity by
    /// 1.5 %), then A = 50 -> 20 (1.098 -> 1.006, see the shifting
    /// default in [`LiquidConfig::from_scene`]). Density diffusion alone
    /// moves it by 0.4 %.
    #[test]
    fn taylor_green_decay_within_2_percent() {
        let on = taylor_green_ratio("");
        eprintln!("Taylor-Green 50x50, t = 2: peak speed / exact {on:.4} with the remedies on");
        assert!(
            (on - 1.0).abs() < 0.02,
            "remedies on: peak speed / exact = {on:.4}"
        );
    }

    /// Without density diffusion and shifting the particles clump along
    /// the stagnation streamlines and the vortex decays far too fast
    /// (measured 0.16 with shifting off alone): the stability case.
    #[test]
    fn taylor_green_without_remedies_fails() {
        let off = taylor_green_ratio("density_diffusion = false\nshifting = false");
        eprintln!("Taylor-Green 50x50, t = 2: peak speed / exact {off:.4} with the remedies off");
        assert!(
            (off - 1.0).abs() > 0.2,
            "remedies off: peak speed / exact = {off:.4}, expected the failure"
        );
    }

    /// `dfsph` at its defaults, or with the tank tests' solve settings at
    /// the density tolerance `$tol`.
    macro_rules! dfsph_method {
        () => {
            "[method]\npressure = \"dfsph\""
        };
        ($tol:literal) => {
            concat!(
                dfsph_method!(),
                "\ndensity_tolerance = ",
                $tol,
                "\ndivergence_tolerance = 0.01\nmax_iterations = 1000"
            )
        };
    }
    const DFSPH: &str = dfsph_method!();
    /// `dfsph` with the solve tolerances of the tank tests.
    const DFSPH_TANK: &str = dfsph_method!("1e-4");
    /// The tank's method at a tenth of [`DFSPH_TANK`]'s density tolerance
    /// (0.001 %): the tolerance the pressure test needs (`dfsph_hydrostatic_tank`).
    const DFSPH_TANK_TIGHT: &str = dfsph_method!("1e-5");
    /// The tank's method at the density tolerance 1e-6, which a column at
    /// rest needs at H/dx = 40 (`dfsph_hydrostatic_tank_particles_stay_at_rest`).
    const DFSPH_TANK_FINE: &str = dfsph_method!("1e-6");

    /// Runs `s` to `end` in frames of `every`, returning the frames' mean
    /// density-solve and divergence-solve iterations and the largest final
    /// density-solve error.
    fn dfsph_run<const D: usize>(s: &mut Liquid<D>, end: f64, every: f64) -> (f64, f64, f64) {
        let times: Vec<f64> = (0..=(end / every).round() as usize)
            .map(|k| k as f64 * every)
            .collect();
        let frames = run_to(s, times);
        let ds: Vec<Diagnostics> = frames.into_iter().skip(1).map(|f| f.1).collect();
        solve_stats(&ds)
    }

    /// The mean density-solve and divergence-solve iterations of the
    /// frames' last steps `ds` and their largest final density-solve error.
    fn solve_stats(ds: &[Diagnostics]) -> (f64, f64, f64) {
        let get = |k: &'static str| ds.iter().map(move |d| d.get(k).unwrap());
        let n = ds.len() as f64;
        (
            get("iterations").sum::<f64>() / n,
            get("divergence_iterations").sum::<f64>() / n,
            get("density_solve_error").fold(0.0, f64::max),
        )
    }

    #[test]
    fn dfsph_hydrostatic_tank() {
        let h = 0.05;
        // The worst layer-mean error of the frames from t = 0.5 on, and the
        // frames' last steps.
        let (err, s, frames) = tank_pressure_error(DFSPH_TANK_TIGHT, 2.0);
        let (it, div, worst) = solve_stats(&frames);
        let (err_end, single) = hydrostatic_error(&s);
        let v = s.max_speed() / (9.81f64).sqrt();
        eprintln!(
            "dfsph hydrostatic tank 2D H/dx = {}: layer-mean pressure error {err:.4} of rho0 g H (worst frame of t = 0.5-2; {err_end:.4} at t = 2, single particles {single:.4}), max speed {v:.2e} sqrt(gH), iterations {it:.1} + {div:.1}, worst solve error {worst:.2e}, dt limit {:?}",
            1.0 / h,
            s.dt_limit
        );
        // Measured at the preset's defaults (h/dx = 1.39, the continuity
        // surface density, dry walls left out): worst frame 0.0086, 0.0073
        // at t = 2 with single particles at 0.0075, 10.6 + 1.0 iterations
        // in the frames' last steps. Before those (h/dx = 1.5, summation
        // surface density): worst frame 0.0096, 0.0070 at t = 2 with
        // single particles at 0.0158, 66.5 density iterations; layer mean
        // against the surface the particles represent, at H/dx = 20
        // (wcsph: 0.2 %). Two parts,
        // found at a density tolerance of 1e-6 (converged, 0.0125-0.013
        // before the first): the SPH gradient of a linear pressure is
        // 0.77 % short on the lattice (`lattice::lattice_gradient_moment`,
        // which the output now carries), and a level about a quarter of a
        // spacing above the represented surface, uniform in depth, from
        // the free surface's layers. At H/dx = 40 the steps sampled over
        // t = 0.7-6.5 are 0.6-1.2 % off; under the force limit most of t
        // = 3-17 was 3-18 % off, the phase of a two-step bounce of the
        // column that the pressure limit removed. The level wanders with the solve's
        // slack: at the tolerance 1e-4 of `DFSPH_TANK` the frames swing
        // between 0.4 % and 2.1 % (3.4 % before the gradient moment), the
        // column rising and falling on the bottom wall, which a
        // least-squares correction of the uniform offset after the warm
        // start did not change. Bound: the issue's 1 %.
        assert!(
            err < 0.01,
            "layer-mean pressure deviates from rho0 g (H - y) by {err:.4} of rho0 g H"
        );
        // Measured 8.4e-4 sqrt(gH) at t = 2 (1.17e-2 with the summation
        // surface density at h/dx = 1.5); the settling target of
        // `dfsph_hydrostatic_tank_particles_stay_at_rest`: 1e-3.
        assert!(v < 1e-3, "max speed {v:.2e} sqrt(gH) after settling");
        // Every frame's last density solve reached its tolerance (1e-5).
        assert!(worst <= 1e-5, "density solve ended at {worst:.2e}");
    }

    /// `dfsph`'s reported pressure ([`dfsph::reported_pressure`]) against
    /// its two properties, on the 2D tank's initial lattice: a linear field
    /// comes back exactly at every fluid particle (the walls and the free
    /// surface included) times the lattice's gradient moment
    /// ([`lattice::lattice_gradient_moment`], 0.9923), and alternate layers of +-1 (the mode the
    /// pressure operator cannot see) come back at the lattice's kernel
    /// average in the interior, 6.9 % for Wendland C2 at h/dx = 1.5.
    #[test]
    fn dfsph_reported_pressure_keeps_linear_fields_and_damps_the_layer_mode() {
        let sc = scene(
            "sph2d",
            "hydrostatic_tank",
            0.05,
            1.0,
            concat!(dfsph_method!("1e-4"), "\nh_ratio = 1.5"),
        );
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        let fluid: Vec<usize> = s.fluid().collect();
        for &i in &fluid {
            s.p[i] = 3.0 + 2.0 * s.pos[0][i] - 5.0 * s.pos[1][i];
        }
        // The output is the filter's times the lattice's gradient moment.
        let c = s.gradient_moment;
        assert!((c - 0.9923).abs() < 1e-4, "gradient moment {c}");
        let linear = s
            .fluid_pressure()
            .iter()
            .zip(&fluid)
            .map(|(p, &i)| (p - c * s.p[i]).abs())
            .fold(0.0, f64::max);
        let dx = s.config.dx;
        let layer = |y: f64| (y / dx) as i64;
        for &i in &fluid {
            s.p[i] = if layer(s.pos[1][i]) % 2 == 0 {
                1.0
            } else {
                -1.0
            };
        }
        let reach = (2.0 * s.kernel.h() / dx).ceil() as i64;
        let filtered = s.fluid_pressure();
        let top = fluid.iter().map(|&i| s.pos[1][i]).fold(0.0, f64::max) + 0.5 * dx;
        let (lo, hi) = (s.inner_lo, [s.inner_hi[0], top]);
        let interior = fluid.iter().enumerate().filter(|&(_, &i)| {
            let (x, y) = (s.pos[0][i], s.pos[1][i]);
            (0..2).all(|a| {
                let v = [x, y][a];
                v > lo[a] + reach as f64 * dx && v < hi[a] - reach as f64 * dx
            })
        });
        let (mut worst, mut n) = (0.0f64, 0);
        for (k, &i) in interior {
            worst = worst.max((filtered[k] / (c * s.p[i]) - 0.069).abs());
            n += 1;
        }
        eprintln!(
            "reported pressure: linear field error {linear:.2e}, layer mode kept {:.4} (+- {worst:.1e}) at {n} interior particles",
            0.069
        );
        assert!(linear < 1e-9, "linear field off by {linear:.2e}");
        assert!(n > 50, "only {n} interior particles");
        assert!(worst < 1e-3, "layer mode kept off 6.9 % by {worst:.2e}");
    }

    /// The density solve converges with wide supports, where the operator's
    /// spectrum is wider (the Chebyshev bound follows the lattice's
    /// spectral radius): with the fixed bounds of the default ratios (5 in
    /// 2D, 6 in 3D) the 2D tank diverged in its first step at h/dx = 2.0
    /// and 2.5 (particles at 1e33), the 3D tank at 2.0 (3D at 1.5: 9.3
    /// iterations per step with the fixed bound, 11.0 with 1.5 times the
    /// lattice's radius, 9.4). Tanks of depth 1 at H/dx = 20 (2D) and 8
    /// (3D) to t = 0.3.
    #[test]
    fn dfsph_converges_with_wide_supports() {
        fn check<const D: usize>(solver: &str, h: f64, kernel: &str, ratio: f64) {
            let extra = format!("{DFSPH_TANK}\nkernel = \"{kernel}\"\nh_ratio = {ratio}");
            let sc = scene(solver, "hydrostatic_tank", h, 0.3, &extra);
            let mut s = Liquid::<D>::new(LiquidConfig::<D>::from_scene(&sc).unwrap());
            let (it, div, worst) = dfsph_run(&mut s, 0.3, 0.1);
            eprintln!(
                "dfsph tank {solver} {kernel} h/dx = {ratio}: iterations {it:.1} + {div:.1}, worst solve error {worst:.2e}"
            );
            assert!(
                worst <= 1e-4,
                "{solver} {kernel} h/dx = {ratio}: density solve ended at {worst:.2e}"
            );
            assert!(
                it < 1000.0,
                "{solver} {kernel} h/dx = {ratio}: density solve capped"
            );
        }
        check::<2>("sph2d", 0.05, "wendland_c2", 2.0);
        check::<2>("sph2d", 0.05, "wendland_c2", 2.5);
        check::<2>("sph2d", 0.05, "cubic_spline", 2.0);
        check::<3>("sph3d", 0.125, "wendland_c2", 1.5);
        check::<3>("sph3d", 0.125, "wendland_c2", 2.0);
    }

    #[test]
    fn dfsph_dam_break_2d() {
        let a = 1.0;
        let h = a / 16.0;
        let sc = scene("sph2d", "dam_break", h, 0.8, DFSPH);
        let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
        let m0 = s.diagnostics().get("mass").unwrap();
        let times: Vec<f64> = (0..=40).map(|k| k as f64 * 0.02).collect();
        let frames = run_to(&mut s, times);
        let hist: Vec<(f64, f64)> = frames
            .iter()
            .map(|(f, d)| (f.t, d.get("front").unwrap()))
            .collect();
        let it: Vec<f64> = frames[1..]
            .iter()
            .map(|f| f.1.get("iterations").unwrap())
            .collect();
        let div: Vec<f64> = frames[1..]
            .iter()
            .map(|f| f.1.get("divergence_iterations").unwrap())
            .collect();
        let errs: Vec<f64> = frames[1..]
            .iter()
            .map(|f| f.1.get("density_solve_error").unwrap())
            .collect();
        let mean_it = it.iter().sum::<f64>() / it.len() as f64;
        let mean_div = div.iter().sum::<f64>() / div.len() as f64;
        let capped: Vec<usize> = (0..it.len()).filter(|&k| it[k] >= 100.0).collect();
        let worst = (0..errs.len())
            .filter(|k| !capped.contains(k))
            .map(|k| errs[k])
            .fold(0.0, f64::max);
        // Deepest excursion of a fluid particle past a wall face.
        let past = s
            .fluid_state()
            .iter()
            .map(|(x, _)| (-x[0]).max(-x[1]).max(x[0] - 5.0 * a))
            .fold(f64::NEG_INFINITY, f64::max);
        let dev = martin_moyce_deviation(&hist, a, 9.81);
        eprintln!(
            "dfsph dam break 2D a/16: Martin & Moyce mean deviation {:.1}%, frames' iterations {mean_it:.1} (capped at frames {capped:?}) + divergence {mean_div:.1}, worst final density error of the others {worst:.2e}, deepest past a wall {:.3} dx",
            100.0 * dev,
            past / h
        );
        assert_eq!(m0, s.diagnostics().get("mass").unwrap(), "mass changed");
        assert!(s.check().is_ok());
        assert!(
            past < 0.0,
            "a fluid particle is {:.3} dx past a wall",
            past / h
        );
        // The density solve reaches 5e-4 at every frame but the first (the
        // collapse starting from the hydrostatic pressure of the column),
        // where it stops at its cap of 100 iterations at 8.5e-4.
        assert!(capped.len() <= 1, "capped at frames {capped:?}");
        assert!(worst <= 5e-4, "density solve ended at {worst:.2e}");
        // Measured 6.9 % with the compression residual (6.8 % with the absolute one; 8.2 % at h/dx = 1.3). The issue's bound: 8 %.
        assert!(dev < 0.08, "front deviates by {:.1}%", 100.0 * dev);
    }

    #[test]
    fn dfsph_divergence_tolerance_is_per_step_unless_set() {
        // The divergence solve stops at 0.1 % of density per step, 0.001 /
        // dt in 1/s, or at the rate the scene sets.
        for (keys, fixed) in [("", None), ("\ndivergence_tolerance = 0.02", Some(0.02))] {
            let sc = scene(
                "sph2d",
                "dam_break",
                1.0 / 16.0,
                0.2,
                &format!("{DFSPH}{keys}"),
            );
            let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
            let (mut above_fixed, mut iterations) = (0, 0);
            for _ in 0..40 {
                let dt = s.stable_dt();
                s.step(dt);
                let r = s.solve_report();
                let tol = fixed.unwrap_or(1e-3 / dt);
                assert!(
                    r.divergence_error <= tol,
                    "{keys}: divergence solve ended at {:.3e}/s against {tol:.3e}",
                    r.divergence_error
                );
                above_fixed += usize::from(r.divergence_error > 0.02);
                iterations += r.divergence_iterations;
            }
            eprintln!("dam break 2D{keys}: {iterations} divergence iterations in 40 steps, {above_fixed} ended above 0.02/s");
            if fixed.is_none() {
                // The per-step tolerance (0.1-0.2/s here) is the looser.
                assert!(above_fixed > 0, "every step ended below 0.02/s");
            }
        }
    }

    #[test]
    fn dfsph_residuals_count_compression_or_every_pushed_particle() {
        // The same 2D dam break with each residual: the absolute one also
        // counts the particles the iteration over-expands, so it needs
        // more iterations for the same tolerance, and the flow is the same.
        let run = |residual: &str| {
            // A fixed divergence tolerance: the per-step default leaves the
            // density solve more to do, which it counts differently.
            let keys = format!("{DFSPH}\nresidual = \"{residual}\"\ndivergence_tolerance = 0.1");
            let sc = scene("sph2d", "dam_break", 1.0 / 16.0, 0.4, &keys);
            let mut s = Liquid::<2>::new(LiquidConfig::<2>::from_scene(&sc).unwrap());
            let (it, div, worst) = dfsph_run(&mut s, 0.4, 0.02);
            (it, div, worst, s.front())
        };
        let (c_it, c_div, c_worst, c_front) = run("compression");
        let (a_it, a_div, a_worst, a_front) = run("absolute");
        eprintln!(
            "dam break 2D a/16 to t = 0.4: compression {c_it:.1} + {c_div:.1} iterations, front {c_front:.4}; absolute {a_it:.1} + {a_div:.1}, front {a_front:.4}"
        );
        assert!(
            c_worst <= 5e-4 && a_worst <= 5e-4,
            "{c_worst:.2e} {a_worst:.2e}"
        );
        assert!(
            c_it + c_div < 0.85 * (a_it + a_div),
            "compression {c_it:.1} + {c_div:.1}, absolute {a_it:.1} + {a_div:.1}"
        );
        assert!(
            (c_front - a_front).abs() < 0.01 * a_front,
            "fronts {c_front} and {a_front}"
        );
    }

    #[test]
    fn dfsph_dam_break_3d_runs_and_stays_in_the_tank() {
        let sc = scene(
            "sph3d",
            "dam_break",
            1.0 / 8.0,
            0.2,
            &format!("{DFSPH}\n[params]\ndepth = 0.5"),
        );
        let mut s = Liquid::<3>::new(LiquidConfig::<3>::from_scene(&sc).unwrap());
        let m0 = s.diagnostics().get("mass").unwrap();
        let (it, div, worst) = dfsph_run(&mut s, 0.2, 0.02);
        let front = s.front();
        eprintln!(
            "dfsph dam break 3D a/8: {} particles, front {front:.3} at t = 0.2 (Martin & Moyce ~1.26), iterations {it:.1} + {div:.1}, worst final density error {worst:.2e}",
            s.n_particles()
        );
        assert_eq!(m0, s.diagnostics().get("mass").unwrap());
        assert!(s.check().is_ok());
        assert!(front > 1.05 && front < 1.6, "front {front} at t = 0.2");
        assert!(worst <= 5e-4, "density solve ended at {worst:.2e}");
    }

    /// Mean density iterations of the frames' last steps and the worst
    /// final density error of `sc` run to `end` in frames of `every` with
    /// the given iteration.
    fn solve_iterations<const D: usize>(
        sc: &Scene,
        end: f64,
        every: f64,
        iteration: dfsph::Iteration,
    ) -> (f64, f64) {
        let mut c = LiquidConfig::<D>::from_scene(sc).unwrap();
        match &mut c.pressure {
            Pressure::Dfsph(set) => set.iteration = iteration,
            Pressure::Wcsph => unreachable!("a dfsph scene"),
        }
        let mut s = Liquid::<D>::new(c);
        let (it, _, worst) = dfsph_run(&mut s, end, every);
        (it, worst)
    }

    #[test]
    fn dfsph_chebyshev_needs_fewer_iterations_than_relaxed_jacobi() {
        use dfsph::Iteration::{Chebyshev, Jacobi};
        let tank = scene("sph2d", "hydrostatic_tank", 0.05, 0.5, DFSPH_TANK);
        // The absolute residual counts what Chebyshev's extrapolation
        // overshoots too. Under the compression one (the flows' default)
        // the relaxed Jacobi iteration, which undershoots, stopped at its
        // minimum of 2 iterations per step against Chebyshev's 3.5.
        let dam_keys = format!("{DFSPH}\nresidual = \"absolute\"");
        let dam = scene("sph2d", "dam_break", 1.0 / 16.0, 0.4, &dam_keys);
        let cases = [
            (
                "2D tank",
                solve_iterations::<2>(&tank, 0.5, 0.05, Chebyshev),
                solve_iterations::<2>(&tank, 0.5, 0.05, Jacobi),
                1e-4,
            ),
            (
                "2D dam break",
                solve_iterations::<2>(&dam, 0.4, 0.02, Chebyshev),
                solve_iterations::<2>(&dam, 0.4, 0.02, Jacobi),
                5e-4,
            ),
        ];
        for (name, (cheb, cheb_err), (jac, jac_err), tol) in cases {
            eprintln!(
                "dfsph {name}: density iterations per step {cheb:.1} (Chebyshev) vs {jac:.1} (relaxed Jacobi), worst final errors {cheb_err:.2e} and {jac_err:.2e}"
            );
            assert!(cheb_err <= tol, "{name}: Chebyshev ended at {cheb_err:.2e}");
            assert!(jac_err <= tol, "{name}: Jacobi ended at {jac_err:.2e}");
            // Measured 3.3 against 10.7 (tank, at the preset's h/dx = 1.39
            // and continuity surface density; 5.4 against 39.3 at 1.5 with
            // the summation one) and 4.8 against 10.4 (dam
            // break) with the relaxation 2 / hi = 0.40 under the pressure
            // limit of the time step (4.5 against 16.1 and 5.4 against
            // 13.6 before it; at 0.5: 14.3 and 10.9); the 3D dam break at
            // 1e4 particles: 5.1 against 19.6.
            assert!(
                cheb < 0.6 * jac,
                "{name}: Chebyshev {cheb:.1} iterations per step against Jacobi {jac:.1}"
            );
        }
    }

    #[test]
    fn dfsph_example_scene_is_valid() {
        let sc = Scene::parse(include_str!("../../../scenes/dam_break_2d_dfsph.toml")).unwrap();
        let c = LiquidConfig::<2>::from_scene(&sc).unwrap();
        assert!(matches!(c.pressure, Pressure::Dfsph(_)), "{:?}", c.pressure);
    }

    /// The estimate's pair part, the pairs held (dfsph's rows and the
    /// walls', or wcsph's neighbour list; the other method's storage is
    /// empty) after running `sc` to t = 0.1, and whether the estimate
    /// holds the pair part beside positions and velocities.
    fn pair_estimate<const D: usize>(sc: &Scene) -> (u64, u64, bool) {
        let c = LiquidConfig::<D>::from_scene(sc).unwrap();
        let e = c.estimate();
        let mut s = Liquid::<D>::new(c.clone());
        run_to(&mut s, vec![0.0, 0.1]);
        let pairs = c.pair_bytes(s.n_fluid);
        let whole = e.state_bytes >= pairs + 16 * D as u64 * e.particles as u64;
        let list = size_of_val(s.nl.indices()) as u64;
        (pairs, s.pairs.held_bytes() + list, whole)
    }

    /// The memory estimate counts the neighbour storage: after a few steps
    /// of a dam break (3D `dfsph`, 2D `wcsph`) the pairs held (dfsph's rows
    /// and the walls', wcsph's list) are within the estimate's pair part,
    /// which is at most 3x them (2.5x for dfsph's full rows; its rows keep
    /// each fluid pair once since the half sweeps, and the bound, a
    /// support's worth of walls per particle, stayed). Before, the estimate left them out: at
    /// 1e5 fluid particles the dfsph pairs were about twice the rest of
    /// the state.
    #[test]
    fn estimate_counts_the_pairs() {
        for (solver, extra) in [("sph3d", DFSPH), ("sph2d", "")] {
            let sc = scene(solver, "dam_break", 0.125, 0.1, extra);
            let (estimate, held, whole) = if solver == "sph3d" {
                pair_estimate::<3>(&sc)
            } else {
                pair_estimate::<2>(&sc)
            };
            assert!(whole, "{solver}: the estimate leaves out the pairs");
            eprintln!(
                "{solver}: pairs held {held} bytes, estimated {estimate} ({:.2}x)",
                estimate as f64 / held as f64
            );
            assert!(estimate >= held, "{solver}: {estimate} < {held}");
            assert!(
                estimate as f64 <= 3.0 * held as f64,
                "{solver}: {estimate} > 3 x {held}"
            );
        }
    }

    #[test]
    fn bad_params_name_their_keys() {
        let sc = Scene::parse(
            "name = \"t\"\nsolver = \"sph2d\"\npreset = \"dam_break\"\n[params]\na = -1\nwobble = 2\n[method]\nc0 = 1.0\npressure = \"magic\"\n[time]\nend = 1",
        )
        .unwrap();
        let e = LiquidConfig::<2>::from_scene(&sc).unwrap_err().to_string();
        assert!(e.contains("params.a: must be in"), "{e}");
        assert!(e.contains("params.wobble: unknown key"), "{e}");
        assert!(e.contains("method.c0: must be >= 10 times"), "{e}");
        assert!(e.contains("method.pressure: unknown value"), "{e}");
        let sc = Scene::parse(
            "name = \"t\"\nsolver = \"sph2d\"\npreset = \"dam_break\"\n[method]\npressure = \"dfsph\"\nshifting = false\ndensity_tolerance = 2.0\nmax_iterations = 1\n[time]\nend = 1",
        )
        .unwrap();
        let e = LiquidConfig::<2>::from_scene(&sc).unwrap_err().to_string();
        assert!(
            e.contains("method.shifting: used only by method.pressure = \"wcsph\""),
            "{e}"
        );
        assert!(e.contains("method.density_tolerance: must be in"), "{e}");
        assert!(
            e.contains("method.max_iterations: must be an integer"),
            "{e}"
        );
        let sc = Scene::parse(
            "name = \"t\"\nsolver = \"sph2d\"\npreset = \"dam_break\"\n[method]\ndivergence_tolerance = 0.1\n[time]\nend = 1",
        )
        .unwrap();
        let e = LiquidConfig::<2>::from_scene(&sc).unwrap_err().to_string();
        assert!(
            e.contains("method.divergence_tolerance: used only by method.pressure = \"dfsph\""),
            "{e}"
        );
        let sc = Scene::parse(
            "name = \"t\"\nsolver = \"sph3d\"\npreset = \"taylor_green\"\n[time]\nend = 1",
        )
        .unwrap();
        assert!(LiquidConfig::<3>::from_scene(&sc)
            .unwrap_err()
            .names("preset"));
        for (preset, key, value, expected) in [
            (
                "dam_break",
                "surface_density",
                "\"magic\"",
                "method.surface_density: unknown value \"magic\"",
            ),
            (
                "taylor_green",
                "surface_density",
                "\"continuity\"",
                "method.surface_density: used only by presets with a free surface",
            ),
            (
                "dam_break",
                "residual",
                "\"relative\"",
                "method.residual: unknown value \"relative\"",
            ),
            (
                "poiseuille",
                "residual",
                "\"compression\"",
                "method.residual: used only by presets with a free surface",
            ),
        ] {
            let sc = Scene::parse(&format!(
                "name = \"t\"\nsolver = \"sph2d\"\npreset = \"{preset}\"\n[method]\npressure = \"dfsph\"\n{key} = {value}\n[time]\nend = 1"
            ))
            .unwrap();
            let e = LiquidConfig::<2>::from_scene(&sc).unwrap_err().to_string();
            assert!(e.contains(expected), "{e}");
        }
    }
}
