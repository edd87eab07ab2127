//! `sph1d`: compressible gas dynamics in 1D (section 2.2.1 of the notes).
//!
//! Equal-mass particles carry velocity `u` and specific internal energy
//! `e`; density is the kernel sum `rho_i = sum_j m W(x_ij, h_i)` with a
//! variable smoothing length `h_i = eta m / rho_i` solved by Newton per
//! particle, and the equations of motion are the grad-h ("Omega") form of
//! Springel & Hernquist (2002) / Price (2012):
//!
//! ```text
//! du_i/dt = -sum_j m [ P_i/(Om_i rho_i^2) W'(h_i) + P_j/(Om_j rho_j^2) W'(h_j) + Pi_ij W'bar ] s_ij
//! de_i/dt =  P_i/(Om_i rho_i^2) sum_j m u_ij W'(h_i) s_ij + 1/2 sum_j m Pi_ij u_ij W'bar s_ij
//!            + sum_j m alpha_u v_u (e_i - e_j) / rhobar W'bar
//! ```
//!
//! with `s_ij = sign(x_i - x_j)`, Monaghan's artificial viscosity
//! `Pi_ij = (-alpha cbar mu + beta mu^2) / rhobar`, `mu = hbar u_ij x_ij /
//! (x_ij^2 + 0.01 hbar^2)` for approaching pairs, and Price's (2008)
//! artificial conductivity with `v_u = sqrt(|P_i - P_j| / rhobar)`
//! (`method.conductivity`, the `alpha_u`; 0 turns it off). Ideal gas
//! `P = (gamma - 1) rho e`.
//!
//! Preset `sod_shock_tube` (any Riemann problem) on `[0, 1]`: states
//! `params.left`, `params.right` as `{ rho, u, p }`, interface `params.x0`;
//! `resolution.h` is the left particle spacing, the right spacing follows
//! from equal masses. The walls at 0 and 1 are rows of fixed particles
//! holding the initial states (they act as walls at rest).
use rayon::prelude::*;

use super::check_time_section;
use super::sod::{Primitive, Riemann};
use crate::core::integrators::Integrator;
use crate::core::neighbours::{CellList, NeighbourList};
use crate::core::sph_kernels::KernelKind;
use crate::scene::{Bound, Errors, Scene, SceneError, TableReader};
use crate::solvers::{select_fields, Configured, Diagnostics, Estimate, Failure, Frame, Solver};

/// Presets of `sph1d`.
pub const PRESETS: &[&str] = &["sod_shock_tube"];
/// Fields a frame may carry.
pub const FIELDS: &[&str] = &["rho", "u", "p", "e", "h", "speed", "id"];
/// Default left particle spacing: 640 + 80 = 720 particles for Sod.
pub const DEFAULT_H: f64 = 1.0 / 1280.0;

/// A validated `sph1d` scene.
#[derive(Debug, Clone)]
pub struct Gas1dConfig {
    /// Left state.
    pub left: Primitive,
    /// Right state.
    pub right: Primitive,
    /// Ratio of specific heats.
    pub gamma: f64,
    /// Interface position.
    pub x0: f64,
    /// Left particle spacing.
    pub dx: f64,
    /// Kernel.
    pub kernel: KernelKind,
    /// `h / dx` (smoothing length over particle spacing).
    pub eta: f64,
    /// Artificial viscosity, linear term.
    pub alpha: f64,
    /// Artificial viscosity, quadratic term.
    pub beta: f64,
    /// Artificial conductivity coefficient.
    pub conductivity: f64,
    /// Courant number.
    pub cfl: f64,
    /// Time integrator.
    pub integrator: Integrator,
    fields: Vec<String>,
}

fn read_state(p: &TableReader, key: &str, default: Primitive) -> Primitive {
    let Some(t) = p.table(key) else {
        return default;
    };
    let s = Primitive {
        rho: t.f64("rho", default.rho, Bound::Positive),
        u: t.f64("u", default.u, Bound::Any),
        p: t.f64("p", default.p, Bound::Positive),
    };
    t.finish();
    s
}

/// Reads the `sph1d` part of a scene.
pub fn configure(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    Ok(Box::new(Gas1dConfig::from_scene(scene)?))
}

impl Gas1dConfig {
    /// Validates `[params]`, `[method]`, the time section and the fields.
    pub fn from_scene(scene: &Scene) -> Result<Self, SceneError> {
        let errors = Errors::default();
        if !PRESETS.contains(&scene.preset.as_str()) {
            errors.push(
                "preset",
                format!(
                    "unknown preset \"{}\" for sph1d; expected one of {}",
                    scene.preset,
                    PRESETS.join(", ")
                ),
            );
        }
        let p = TableReader::new("params", &scene.params, &errors);
        let left = read_state(
            &p,
            "left",
            Primitive {
                rho: 1.0,
                u: 0.0,
                p: 1.0,
            },
        );
        let right = read_state(
            &p,
            "right",
            Primitive {
                rho: 0.125,
                u: 0.0,
                p: 0.1,
            },
        );
        let gamma = p.f64("gamma", 1.4, Bound::Within(1.0001, 10.0));
        let x0 = p.f64("x0", 0.5, Bound::Within(0.05, 0.95));
        p.finish();
        let m = TableReader::new("method", &scene.method, &errors);
        let kname = m.choice("kernel", "quintic_spline", KernelKind::NAMES);
        let kernel = KernelKind::from_name(&kname).unwrap_or(KernelKind::QuinticSpline);
        let eta = m.f64("eta", 1.0, Bound::Within(0.8, 3.0));
        let alpha = m.f64("alpha", 1.0, Bound::Within(0.0, 10.0));
        let beta = m.f64("beta", 2.0, Bound::Within(0.0, 20.0));
        let conductivity = m.f64("conductivity", 0.5, Bound::Within(0.0, 10.0));
        let cfl = m.f64("cfl", 0.3, Bound::Within(1e-4, 1.0));
        m.finish();
        check_time_section(scene, &errors, "sph1d");
        let fields = select_fields(
            scene.output.fields.as_ref(),
            FIELDS,
            &["rho", "u", "p", "e", "h"],
            &errors,
        );
        let dx = scene.h.unwrap_or(DEFAULT_H);
        if !(1e-5..=0.05).contains(&dx) {
            errors.push(
                "resolution.h",
                format!("must be in [1e-5, 0.05] for sph1d, got {dx}"),
            );
        }
        if Riemann::new(left, right, gamma).is_none() {
            errors.push(
                "params",
                "the left and right states generate a vacuum; sph1d needs a connected gas",
            );
        }
        errors.into_result(Gas1dConfig {
            left,
            right,
            gamma,
            x0,
            dx,
            kernel,
            eta,
            alpha,
            beta,
            conductivity,
            cfl,
            integrator: scene.time.integrator,
            fields,
        })
    }

    /// Right spacing (equal masses).
    fn dx_right(&self) -> f64 {
        self.dx * self.left.rho / self.right.rho
    }

    /// Wall layers: enough to cover the kernel support at the largest `h`.
    fn wall_layers(&self) -> usize {
        (self.kernel.support() * self.eta * 1.5).ceil() as usize + 2
    }

    fn counts(&self) -> (usize, usize) {
        let nl = (self.x0 / self.dx).round().max(1.0) as usize;
        let nr = ((1.0 - self.x0) / self.dx_right()).round().max(1.0) as usize;
        (nl, nr)
    }
}

impl Configured for Gas1dConfig {
    fn fields(&self) -> &[String] {
        &self.fields
    }

    fn estimate(&self) -> Estimate {
        let (nl, nr) = self.counts();
        let n = nl + nr + 2 * self.wall_layers();
        Estimate {
            particles: n,
            state_bytes: n as u64 * 20 * 8,
        }
    }

    fn build(self: Box<Self>) -> Box<dyn Solver> {
        Box::new(Gas1d::new(*self))
    }
}

/// The `sph1d` state (structures of arrays; walls are the particles with
/// `wall[i] = 1`, kept at their initial state).
pub struct Gas1d {
    config: Gas1dConfig,
    riemann: Riemann,
    t: f64,
    mass: f64,
    x: Vec<f64>,
    u: Vec<f64>,
    e: Vec<f64>,
    id: Vec<u32>,
    /// 1 for wall particles, 0 for gas.
    wall: Vec<u32>,
    rho: Vec<f64>,
    h: Vec<f64>,
    omega: Vec<f64>,
    p: Vec<f64>,
    c: Vec<f64>,
    mu_max: Vec<f64>,
    // Right-hand sides and low-storage registers of x, u, e.
    f: [Vec<f64>; 3],
    q: [Vec<f64>; 3],
    scratch: Vec<f64>,
    scratch_u32: Vec<u32>,
    cells: Option<CellList<1>>,
    nl: NeighbourList,
    last_dt: f64,
    dt_limit: &'static str,
    a_max: f64,
}

impl Gas1d {
    /// Lays out the particles of `config`.
    pub fn new(config: Gas1dConfig) -> Self {
        let (nl, nr) = config.counts();
        let dxl = config.x0 / nl as f64;
        let dxr = (1.0 - config.x0) / nr as f64;
        let mass = config.left.rho * dxl;
        let nw = config.wall_layers();
        let mut x = Vec::new();
        let mut st = Vec::new();
        let mut wall = Vec::new();
        for i in (0..nw).rev() {
            x.push(-(i as f64 + 0.5) * dxl);
            st.push(config.left);
            wall.push(1);
        }
        for i in 0..nl {
            x.push((i as f64 + 0.5) * dxl);
            st.push(config.left);
            wall.push(0);
        }
        // Right spacing from the mass actually used, so masses are equal.
        let dxr_eq = mass / config.right.rho;
        let _ = dxr;
        for i in 0..nr {
            x.push(config.x0 + (i as f64 + 0.5) * dxr_eq);
            st.push(config.right);
            wall.push(0);
        }
        let xr_end = config.x0 + nr as f64 * dxr_eq;
        for i in 0..nw {
            x.push(xr_end + (i as f64 + 0.5) * dxr_eq);
            st.push(config.right);
            wall.push(1);
        }
        let n = x.len();
        let g = config.gamma;
        let rho: Vec<f64> = st.iter().map(|s| s.rho).collect();
        let e = st.iter().map(|s| s.p / ((g - 1.0) * s.rho)).collect();
        let u = st.iter().map(|s| s.u).collect();
        let h = rho.iter().map(|r| config.eta * mass / r).collect();
        let riemann = Riemann::new(config.left, config.right, g).expect("validated: no vacuum");
        let mut s = Gas1d {
            riemann,
            t: 0.0,
            mass,
            x,
            u,
            e,
            id: (0..n as u32).collect(),
            wall,
            rho,
            h,
            omega: vec![1.0; n],
            p: vec![0.0; n],
            c: vec![0.0; n],
            mu_max: vec![0.0; n],
            f: std::array::from_fn(|_| vec![0.0; n]),
            q: std::array::from_fn(|_| vec![0.0; n]),
            scratch: Vec::new(),
            scratch_u32: Vec::new(),
            cells: None,
            nl: NeighbourList::default(),
            last_dt: 0.0,
            dt_limit: "acoustic",
            a_max: 0.0,
            config,
        };
        s.rebuild(true);
        s.density_and_rates();
        s
    }

    /// Rebuilds the cell list (sorting and, if `reorder`, permuting the
    /// particle data) and the neighbour list. Cost O(N).
    fn rebuild(&mut self, reorder: bool) {
        let hmax = self.h.iter().cloned().fold(0.0, f64::max);
        let radius = self.config.kernel.support() * hmax * 1.3;
        let lo = self.x.iter().cloned().fold(f64::INFINITY, f64::min) - radius;
        let hi = self.x.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + radius;
        let (lo, hi) = if lo.is_finite() && hi.is_finite() {
            (lo, hi)
        } else {
            (-1.0, 2.0)
        };
        let mut cells = match self.cells.take() {
            Some(mut c) => match c.reshape([lo], [hi], radius) {
                Ok(()) => c,
                Err(_) => return,
            },
            None => match CellList::<1>::new([lo], [hi], radius, [false]) {
                Ok(c) => c,
                Err(_) => return,
            },
        };
        let mut pos = [std::mem::take(&mut self.x)];
        cells.sort(&pos);
        if reorder {
            let s = &mut self.scratch;
            cells.permute(&mut pos[0], s);
            let [f0, f1, f2] = &mut self.f;
            for v in [
                &mut self.u,
                &mut self.e,
                &mut self.rho,
                &mut self.h,
                &mut self.omega,
                &mut self.p,
                &mut self.c,
                &mut self.mu_max,
                f0,
                f1,
                f2,
            ] {
                cells.permute(v, s);
            }
            cells.permute(&mut self.id, &mut self.scratch_u32);
            cells.permute(&mut self.wall, &mut self.scratch_u32);
            cells.sort(&pos);
        }
        let (h, sup) = (&self.h, self.config.kernel.support() * 1.25);
        self.nl.build_with(&cells, &pos, |i| sup * h[i]);
        self.x = std::mem::take(&mut pos[0]);
        self.cells = Some(cells);
    }

    /// Solves `h_i = eta m / rho_i` by Newton for every gas particle, then
    /// pressures, sound speeds and the rates `f = (dx/dt, du/dt, de/dt)`.
    /// Cost: ~5 Newton sweeps plus one force sweep over the neighbour pairs.
    fn density_and_rates(&mut self) {
        let k = self.config.kernel;
        let (m, eta, g) = (self.mass, self.config.eta, self.config.gamma);
        let nl = &self.nl;
        let x = &self.x;
        let wall = &self.wall;
        let radius_cap = self.h.iter().cloned().fold(0.0, f64::max) * 1.3;
        // Density, h and Omega.
        self.rho
            .par_iter_mut()
            .zip(self.h.par_iter_mut())
            .zip(self.omega.par_iter_mut())
            .enumerate()
            .for_each(|(i, ((rho, h), om))| {
                if wall[i] == 1 {
                    return;
                }
                let mut hh = *h;
                for _ in 0..20 {
                    let (w0, _, dh0) = k.eval(0.0, hh, 1);
                    let (mut s, mut ds) = (m * w0, m * dh0);
                    for &j in nl.of(i) {
                        let (w, _, dh) = k.eval((x[i] - x[j as usize]).abs(), hh, 1);
                        s += m * w;
                        ds += m * dh;
                    }
                    let fval = s - eta * m / hh;
                    let fp = ds + eta * m / (hh * hh);
                    let next = (hh - fval / fp).clamp(0.5 * hh, (1.5 * hh).min(radius_cap));
                    let done = (next - hh).abs() < 1e-7 * hh;
                    hh = next;
                    if done {
                        break;
                    }
                }
                let (w0, _, dh0) = k.eval(0.0, hh, 1);
                let (mut s, mut ds) = (m * w0, m * dh0);
                for &j in nl.of(i) {
                    let (w, _, dh) = k.eval((x[i] - x[j as usize]).abs(), hh, 1);
                    s += m * w;
                    ds += m * dh;
                }
                *h = hh;
                *rho = s;
                *om = 1.0 + hh / s * ds;
            });
        let e = &self.e;
        let rho = &self.rho;
        self.p
            .par_iter_mut()
            .zip(self.c.par_iter_mut())
            .enumerate()
            .for_each(|(i, (p, c))| {
                *p = (g - 1.0) * rho[i] * e[i].max(0.0);
                *c = (g * *p / rho[i]).sqrt();
            });
        let (alpha, beta, au) = (
            self.config.alpha,
            self.config.beta,
            self.config.conductivity,
        );
        let (u, h, om, p, c) = (&self.u, &self.h, &self.omega, &self.p, &self.c);
        let [fx, fu, fe] = &mut self.f;
        fx.par_iter_mut()
            .zip(fu.par_iter_mut())
            .zip(fe.par_iter_mut())
            .zip(self.mu_max.par_iter_mut())
            .enumerate()
            .for_each(|(i, (((fx, fu), fe), mu_max))| {
                if wall[i] == 1 {
                    (*fx, *fu, *fe, *mu_max) = (0.0, 0.0, 0.0, 0.0);
                    return;
                }
                let pi_i = p[i] / (om[i] * rho[i] * rho[i]);
                let (mut acc, mut de, mut mm) = (0.0, 0.0, 0.0f64);
                for &j in nl.of(i) {
                    let j = j as usize;
                    let dx = x[i] - x[j];
                    let r = dx.abs();
                    let s = dx.signum();
                    let (_, dwi, _) = k.eval(r, h[i], 1);
                    let (_, dwj, _) = k.eval(r, h[j], 1);
                    let dwbar = 0.5 * (dwi + dwj);
                    let uij = u[i] - u[j];
                    let pi_j = p[j] / (om[j] * rho[j] * rho[j]);
                    let hbar = 0.5 * (h[i] + h[j]);
                    let rhobar = 0.5 * (rho[i] + rho[j]);
                    let vx = uij * dx;
                    let visc = if vx < 0.0 {
                        let mu = hbar * vx / (dx * dx + 0.01 * hbar * hbar);
                        mm = mm.max(-mu);
                        (-alpha * 0.5 * (c[i] + c[j]) * mu + beta * mu * mu) / rhobar
                    } else {
                        0.0
                    };
                    acc -= m * (pi_i * dwi + pi_j * dwj + visc * dwbar) * s;
                    de += m * (pi_i * uij * dwi * s + 0.5 * visc * uij * dwbar * s);
                    if au > 0.0 {
                        let vu = ((p[i] - p[j]).abs() / rhobar).sqrt();
                        de += m * au * vu * (e[i] - e[j]) / rhobar * dwbar;
                    }
                }
                *fx = u[i];
                *fu = acc;
                *fe = de;
                *mu_max = mm;
            });
    }

    /// Integral L1 and L2 errors of the density against the exact Riemann
    /// solution over `[0, 1]`, `sum_i (m / rho_i) |rho_i - rho_exact(x_i)|`;
    /// `None` once a wave has reached a wall.
    pub fn density_error(&self) -> Option<(f64, f64)> {
        let (smin, smax) = self.riemann.extent();
        let x0 = self.config.x0;
        if x0 + smin * self.t < 0.0 || x0 + smax * self.t > 1.0 {
            return None;
        }
        let (l1, l2) = (0..self.x.len())
            .into_par_iter()
            .filter(|&i| self.wall[i] == 0 && (0.0..=1.0).contains(&self.x[i]))
            .map(|i| {
                let ex = self.riemann.at(self.x[i], x0, self.t).rho;
                let d = (self.rho[i] - ex).abs();
                let vol = self.mass / self.rho[i];
                (vol * d, vol * d * d)
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        Some((l1, l2.sqrt()))
    }

    /// The positions and densities of the gas particles, in order of `x`.
    pub fn profile(&self) -> Vec<(f64, f64)> {
        let mut v: Vec<(f64, f64)> = (0..self.x.len())
            .filter(|&i| self.wall[i] == 0)
            .map(|i| (self.x[i], self.rho[i]))
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    }
}

impl Solver for Gas1d {
    fn time(&self) -> f64 {
        self.t
    }

    fn n_particles(&self) -> usize {
        self.x.len()
    }

    fn stable_dt(&self) -> f64 {
        let cfl = self.config.cfl;
        let (a, b) = (self.config.alpha, self.config.beta);
        let (acoustic, force) = (0..self.x.len())
            .into_par_iter()
            .filter(|&i| self.wall[i] == 0)
            .map(|i| {
                let vsig = self.c[i] + 1.2 * (a * self.c[i] + b * self.mu_max[i]);
                let ac = self.h[i] / vsig.max(1e-300);
                let fa = (self.h[i] / self.f[1][i].abs().max(1e-300)).sqrt();
                (ac, fa)
            })
            .reduce(
                || (f64::INFINITY, f64::INFINITY),
                |x, y| (x.0.min(y.0), x.1.min(y.1)),
            );
        (cfl * acoustic).min(0.25 * force)
    }

    /// Cost: per stage, one Newton density solve (~5 sweeps over the pairs)
    /// and one force sweep; the neighbour lists are rebuilt every stage.
    fn step(&mut self, dt: f64) {
        let cfl = self.config.cfl;
        let acoustic_only = {
            let (a, b) = (self.config.alpha, self.config.beta);
            (0..self.x.len())
                .filter(|&i| self.wall[i] == 0)
                .map(|i| {
                    self.h[i] / (self.c[i] + 1.2 * (a * self.c[i] + b * self.mu_max[i])).max(1e-300)
                })
                .fold(f64::INFINITY, f64::min)
                * cfl
        };
        self.dt_limit = if dt >= acoustic_only * (1.0 - 1e-9) {
            "acoustic"
        } else {
            "force_or_frame"
        };
        // The rates of the current state are those computed at the end of
        // the last step (or at construction): reorder them with the particles.
        self.rebuild(true);
        let n = self.x.len();
        for q in &mut self.q {
            q.resize(n, 0.0);
        }
        for (k, st) in self.config.integrator.stages().iter().enumerate() {
            if k > 0 {
                self.rebuild(false);
                self.density_and_rates();
            }
            let (a, b) = (st.a, st.b);
            let [x, u, e] = [&mut self.x, &mut self.u, &mut self.e];
            for ((y, q), f) in [x, u, e].into_iter().zip(&mut self.q).zip(&self.f) {
                y.par_iter_mut()
                    .zip(q.par_iter_mut())
                    .zip(f.par_iter())
                    .for_each(|((y, q), f)| {
                        *q = a * *q + dt * f;
                        *y += b * *q;
                    });
            }
        }
        self.t += dt;
        self.last_dt = dt;
        self.rebuild(false);
        self.density_and_rates();
        self.a_max = self.f[1].iter().map(|a| a.abs()).fold(0.0, f64::max);
    }

    fn snapshot(&self, fields: &[String]) -> Frame {
        let fields = fields
            .iter()
            .map(|name| {
                let v = match name.as_str() {
                    "rho" => self.rho.clone(),
                    "u" => self.u.clone(),
                    "p" => self.p.clone(),
                    "e" => self.e.clone(),
                    "h" => self.h.clone(),
                    "speed" => self.u.iter().map(|u| u.abs()).collect(),
                    "id" => self.id.iter().map(|&i| i as f64).collect(),
                    other => unreachable!("field {other} was validated"),
                };
                (name.clone(), v)
            })
            .collect();
        Frame {
            t: self.t,
            dim: 1,
            positions: vec![self.x.clone()],
            fields,
            grids: Vec::new(),
        }
    }

    fn diagnostics(&self) -> Diagnostics {
        let mut d = Diagnostics::default();
        let gas: Vec<usize> = (0..self.x.len()).filter(|&i| self.wall[i] == 0).collect();
        let mass = gas.len() as f64 * self.mass;
        let ke: f64 = gas
            .iter()
            .map(|&i| 0.5 * self.mass * self.u[i] * self.u[i])
            .sum();
        let ie: f64 = gas.iter().map(|&i| self.mass * self.e[i]).sum();
        let vmax = gas.iter().map(|&i| self.u[i].abs()).fold(0.0, f64::max);
        d.num("mass", mass)
            .num("kinetic_energy", ke)
            .num("internal_energy", ie)
            .num("total_energy", ke + ie)
            .num("max_speed", vmax)
            .text("dt_limit", self.dt_limit);
        if let Some((l1, l2)) = self.density_error() {
            d.num("error_l1", l1).num("error_l2", l2);
        }
        d
    }

    fn check(&self) -> Result<(), Failure> {
        let bad = (0..self.x.len()).into_par_iter().find_any(|&i| {
            !(self.x[i].is_finite()
                && self.u[i].is_finite()
                && self.e[i].is_finite()
                && self.rho[i].is_finite())
        });
        if let Some(i) = bad {
            return Err(Failure {
                check: "non_finite",
                detail: format!(
                    "particle {} has x {}, u {}, e {}, rho {} at t = {:.6}",
                    self.id[i], self.x[i], self.u[i], self.e[i], self.rho[i], self.t
                ),
            });
        }
        if let Some(i) =
            (0..self.x.len()).find(|&i| self.wall[i] == 0 && !(-0.05..=1.05).contains(&self.x[i]))
        {
            return Err(Failure {
                check: "left_domain",
                detail: format!(
                    "gas particle {} at x = {:.4} passed a wall at t = {:.6}",
                    self.id[i], self.x[i], self.t
                ),
            });
        }
        if let Some(i) = (0..self.x.len()).find(|&i| self.wall[i] == 0 && self.e[i] < 0.0) {
            return Err(Failure {
                check: "negative_energy",
                detail: format!(
                    "particle {} has e = {:e} at t = {:.6}",
                    self.id[i], self.e[i], self.t
                ),
            });
        }
        let limit = self.stable_dt();
        if self.last_dt > 3.0 * limit / self.config.cfl.max(1e-3) {
            return Err(Failure {
                check: "cfl",
                detail: format!(
                    "dt {:e} is {:.1} times the acoustic limit {:e}",
                    self.last_dt,
                    self.last_dt / limit,
                    limit
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solvers::driver::{run, Plan};
    use std::sync::atomic::AtomicBool;

    fn sod(h: f64, method: &str) -> Gas1d {
        let s = Scene::parse(&format!(
            "name = \"sod\"\nsolver = \"sph1d\"\npreset = \"sod_shock_tube\"\n[resolution]\nh = {h}\n[time]\nend = 0.2\n[method]\n{method}"
        ))
        .unwrap();
        let mut g = Gas1d::new(Gas1dConfig::from_scene(&s).unwrap());
        let plan = Plan {
            frame_times: vec![0.0, 0.2],
            dt: None,
            fields: vec![],
        };
        let r = run(
            &mut g,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(
            r.outcome,
            crate::solvers::driver::Outcome::Completed,
            "{:?}",
            r.outcome
        );
        g
    }

    #[test]
    fn sod_l1_density_error_and_order() {
        let coarse = sod(1.0 / 640.0, "");
        let fine = sod(1.0 / 1280.0, "");
        assert_eq!(
            fine.x
                .iter()
                .zip(&fine.wall)
                .filter(|(_, &w)| w == 0)
                .count(),
            720
        );
        let (e1, _) = coarse.density_error().unwrap();
        let (e2, l2) = fine.density_error().unwrap();
        let order = (e1 / e2).log2();
        eprintln!("Sod L1(rho): 360 particles {e1:.3e}, 720 particles {e2:.3e} (L2 {l2:.3e}), order {order:.2}");
        assert!(
            e2 <= 2.5e-3,
            "L1(rho) at 720 particles = {e2:.3e} > 2.5e-3 (360: {e1:.3e})"
        );
        assert!(
            order > 0.6,
            "L1 errors {e1:.3e} -> {e2:.3e}: order {order:.2}"
        );
    }

    #[test]
    fn bad_states_name_their_keys() {
        let s = Scene::parse(
            "name = \"s\"\nsolver = \"sph1d\"\npreset = \"sod_shock_tube\"\n[params]\nleft = { rho = -1, u = 0, p = 1 }\n[params.right]\nq = 1\n[time]\nend = 0.2",
        )
        .unwrap();
        let e = Gas1dConfig::from_scene(&s).unwrap_err().to_string();
        assert!(e.contains("params.left.rho: must be > 0, got -1"), "{e}");
        assert!(e.contains("params.right.q: unknown key"), "{e}");
        let s = Scene::parse("name = \"s\"\nsolver = \"sph1d\"\npreset = \"sod_shock_tube\"\n[time]\nend = 0.2\nlcfl = 0.1").unwrap();
        assert!(Gas1dConfig::from_scene(&s).unwrap_err().names("time.lcfl"));
    }
}
