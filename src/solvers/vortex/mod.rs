//! `vortex2d`: the 2D vortex particle method (remeshed vortex-in-cell, and
//! grid-free Biot-Savart summed directly or by the fast multipole method),
//! following Koumoutsakos, Cottet & Rossinelli, "Flow simulations using
//! particles" (sections 2.2.2, 2.3.2 and Algorithm 1).
//!
//! This module reads scenes and adapts [`vic::VortexSolver2`] to the
//! [`Solver`] trait. Presets: `lamb_oseen` and `taylor_green` (exact
//! solutions, `error_l2` every frame), `elliptical_vortex`,
//! `vortex_merger`, `random_blobs`.
pub mod initial_conditions;
pub mod vic;

use std::f64::consts::PI;
use std::sync::Mutex;

use self::initial_conditions as ic;
use self::vic::{Domain, GuardFailure, VelocityMethod, VortexConfig, VortexSolver2};
use super::{select_fields, Configured, Diagnostics, Estimate, Failure, Frame, GridField, Solver};
use crate::core::rng::SplitMix64;
use crate::scene::{Bound, Errors, Scene, SceneError, TableReader};

/// Presets of `vortex2d`.
pub const PRESETS: &[&str] = &[
    "lamb_oseen",
    "taylor_green",
    "elliptical_vortex",
    "vortex_merger",
    "random_blobs",
];
/// Particle fields a frame may carry (`omega` also as the grid field `/grid/omega`).
pub const FIELDS: &[&str] = &["id", "omega", "u", "v", "gamma", "grid_omega"];

#[derive(Debug, Clone)]
enum Preset {
    LambOseen {
        gamma: f64,
        t0: f64,
        center: [f64; 2],
    },
    TaylorGreen,
    Ellipse(ic::EllipticalPatch, [f64; 2]),
    Merger {
        blobs: [ic::GaussianBlob; 2],
    },
    RandomBlobs {
        n: usize,
        seed: u64,
        clustered: bool,
    },
}

/// A validated `vortex2d` scene.
#[derive(Debug, Clone)]
pub struct VortexScene {
    preset: Preset,
    cfg: VortexConfig,
    fields: Vec<String>,
}

/// Reads the `vortex2d` part of a scene.
pub fn configure(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    Ok(Box::new(VortexScene::from_scene(scene)?))
}

impl VortexScene {
    /// Validates `[params]`, `[method]` and the output fields.
    pub fn from_scene(scene: &Scene) -> Result<Self, SceneError> {
        let errors = Errors::default();
        let p = TableReader::new("params", &scene.params, &errors);
        let nu = p.f64(
            "nu",
            if scene.preset == "taylor_green" {
                0.01
            } else {
                0.0
            },
            Bound::NonNegative,
        );
        let default_h = match scene.preset.as_str() {
            "taylor_green" => 2.0 * PI / 64.0,
            "random_blobs" => 1.0 / 64.0,
            _ => 0.05,
        };
        let mut h = scene.h.unwrap_or(default_h);
        let preset = match scene.preset.as_str() {
            "lamb_oseen" => Some(Preset::LambOseen {
                gamma: p.f64("gamma", 1.0, Bound::Any),
                // With nu = 0.01 the core radius^2 4 nu t0 starts at 1.
                t0: p.f64("t0", 25.0, Bound::Positive),
                center: p.array("center", [0.0, 0.0]),
            }),
            "taylor_green" => {
                // h must divide the period: the nearest spacing that does.
                let n = (2.0 * PI / h).round().max(4.0);
                h = 2.0 * PI / n;
                Some(Preset::TaylorGreen)
            }
            "elliptical_vortex" => {
                let ratio = p.f64("ratio", 2.0, Bound::Within(1.0, 10.0));
                let a = p.f64("a", 1.0, Bound::Positive);
                Some(Preset::Ellipse(
                    ic::EllipticalPatch {
                        omega0: p.f64("omega0", 1.0, Bound::Any),
                        a,
                        b: a / ratio,
                        angle: p.f64("angle", 0.0, Bound::Any),
                        power: p.usize("power", 3, 1, 12) as i32,
                    },
                    p.array("center", [0.0, 0.0]),
                ))
            }
            "vortex_merger" => {
                let separation = p.f64("separation", 1.0, Bound::Positive);
                let sigma = p.f64("sigma", 0.3, Bound::Positive);
                let circulation = p.f64("gamma", 1.0, Bound::Any);
                Some(Preset::Merger {
                    blobs: ic::corotating_pair(separation, circulation, sigma),
                })
            }
            "random_blobs" => Some(Preset::RandomBlobs {
                n: p.usize("n", 1000, 0, 50_000_000),
                seed: p.usize("seed", 1, 0, usize::MAX) as u64,
                clustered: p.choice("distribution", "uniform", &["uniform", "gaussian_clusters"])
                    == "gaussian_clusters",
            }),
            other => {
                errors.push(
                    "preset",
                    format!(
                        "unknown preset \"{other}\" for vortex2d; expected one of {}",
                        PRESETS.join(", ")
                    ),
                );
                None
            }
        };
        p.finish();

        let m = TableReader::new("method", &scene.method, &errors);
        let velocity = m.choice("velocity", "vic", &["vic", "direct", "fmm", "treecode"]);
        let sigma = m.f64("sigma", h, Bound::Positive);
        let tolerance = m.f64("tolerance", 1e-6, Bound::Within(1e-14, 0.1));
        let leaf_size = m.usize("leaf_size", 40, 1, 100_000);
        let remesh = m.bool("remesh", true);
        let cutoff = m.f64("cutoff", 1e-8, Bound::Within(0.0, 0.5));
        m.finish();
        let fields = select_fields(
            scene.output.fields.as_ref(),
            FIELDS,
            &["omega", "u", "v"],
            &errors,
        );
        if scene.time.integrator != crate::core::integrators::Integrator::Rk3 {
            errors.push(
                "time.integrator",
                "vortex2d steps with rk3 (Williamson) only",
            );
        }
        let method = match velocity.as_str() {
            "direct" => VelocityMethod::Direct { sigma },
            "fmm" | "treecode" => VelocityMethod::Fast {
                sigma,
                tolerance,
                leaf_size,
                treecode: velocity == "treecode",
            },
            _ => VelocityMethod::Vic,
        };
        if matches!(preset, Some(Preset::TaylorGreen)) && velocity != "vic" {
            errors.push(
                "method.velocity",
                "the periodic taylor_green preset needs \"vic\" (no periodic Biot-Savart)",
            );
        }
        let mut cfg = match preset {
            Some(Preset::TaylorGreen) => {
                VortexConfig::periodic(0.0, 0.0, 2.0 * PI, 2.0 * PI, h, nu)
            }
            _ => VortexConfig::free_space(h, nu),
        };
        cfg.method = method;
        cfg.remesh = remesh;
        cfg.cutoff = cutoff;
        if let Some(c) = scene.time.lcfl {
            cfg.lcfl = c;
        }
        if let Some(dt) = scene.time.dt {
            if dt > cfg.diffusion_dt_limit() {
                errors.push(
                    "time.dt",
                    format!(
                        "{dt} exceeds the diffusion limit h^2/(4 nu) = {:.4e}",
                        cfg.diffusion_dt_limit()
                    ),
                );
            }
        }
        let out = preset.map(|preset| VortexScene {
            preset,
            cfg,
            fields,
        });
        errors
            .into_result(out)
            .map(|o| o.expect("a preset when there is no error"))
    }

    /// The initial particles.
    fn build_solver(&self) -> Result<VortexSolver2, String> {
        let cfg = self.cfg;
        let h = cfg.h;
        let r = match &self.preset {
            Preset::LambOseen { gamma, t0, center } => {
                let four_nu_t = 4.0 * cfg.nu.max(0.0) * t0;
                // Core radius^2: 4 nu t0 when viscous, else t0 itself.
                let core2 = if four_nu_t > 0.0 { four_nu_t } else { *t0 };
                let reach = (core2 * (1.0 / cfg.cutoff.max(1e-16)).ln()).sqrt() + 2.0 * h;
                let (g, c) = (*gamma, *center);
                VortexSolver2::from_vorticity(
                    cfg,
                    [c[0] - reach, c[0] + reach, c[1] - reach, c[1] + reach],
                    move |x, y| ic::lamb_oseen_omega(x - c[0], y - c[1], g, core2),
                )
            }
            Preset::TaylorGreen => {
                let nu = cfg.nu;
                VortexSolver2::from_vorticity(cfg, [0.0, 2.0 * PI, 0.0, 2.0 * PI], move |x, y| {
                    ic::taylor_green_omega(x, y, nu, 0.0)
                })
            }
            Preset::Ellipse(e, c) => {
                let (e, c) = (*e, *c);
                let reach = e.a + 2.0 * h;
                VortexSolver2::from_vorticity(
                    cfg,
                    [c[0] - reach, c[0] + reach, c[1] - reach, c[1] + reach],
                    move |x, y| e.omega(x - c[0], y - c[1]),
                )
            }
            Preset::Merger { blobs } => {
                let blobs = *blobs;
                let reach = blobs
                    .iter()
                    .map(|b| b.x.abs().max(b.y.abs()) + 7.0 * b.sigma)
                    .fold(0.0, f64::max)
                    + 2.0 * h;
                VortexSolver2::from_vorticity(cfg, [-reach, reach, -reach, reach], move |x, y| {
                    ic::blobs_omega(&blobs, x, y)
                })
            }
            Preset::RandomBlobs { n, seed, clustered } => {
                let (x, y, g) = random_points(*n, *seed, *clustered);
                VortexSolver2::new(cfg, x, y, g)
            }
        };
        r.map_err(|e| e.to_string())
    }

    fn exact_omega(&self, x: f64, y: f64, t: f64) -> Option<f64> {
        match &self.preset {
            Preset::LambOseen { gamma, t0, center } if self.cfg.nu > 0.0 => {
                Some(ic::lamb_oseen_omega(
                    x - center[0],
                    y - center[1],
                    *gamma,
                    4.0 * self.cfg.nu * (t + t0),
                ))
            }
            Preset::TaylorGreen => Some(ic::taylor_green_omega(x, y, self.cfg.nu, t)),
            _ => None,
        }
    }
}

/// Seeded particles in the unit square: uniform, or in 8 Gaussian clusters;
/// strengths uniform in [-1, 1].
fn random_points(n: usize, seed: u64, clustered: bool) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut r = SplitMix64::new(seed);
    let centres: Vec<(f64, f64)> = (0..8)
        .map(|_| (0.15 + 0.7 * r.next_f64(), 0.15 + 0.7 * r.next_f64()))
        .collect();
    let (mut x, mut y, mut g) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for i in 0..n {
        let (px, py) = if clustered {
            let (cx, cy) = centres[i % centres.len()];
            // Box-Muller, clamped to the unit square.
            let (u1, u2) = (r.next_f64().max(1e-300), r.next_f64());
            let rad = 0.03 * (-2.0 * u1.ln()).sqrt();
            (
                (cx + rad * (2.0 * PI * u2).cos()).clamp(0.0, 1.0),
                (cy + rad * (2.0 * PI * u2).sin()).clamp(0.0, 1.0),
            )
        } else {
            (r.next_f64(), r.next_f64())
        };
        x.push(px);
        y.push(py);
        g.push(2.0 * r.next_f64() - 1.0);
    }
    (x, y, g)
}

impl Configured for VortexScene {
    fn fields(&self) -> &[String] {
        &self.fields
    }

    fn estimate(&self) -> Estimate {
        let h2 = self.cfg.h * self.cfg.h;
        let particles = match &self.preset {
            Preset::LambOseen { t0, .. } => {
                let core2 = if self.cfg.nu > 0.0 {
                    4.0 * self.cfg.nu * t0
                } else {
                    *t0
                };
                (PI * core2 * (1.0 / self.cfg.cutoff.max(1e-16)).ln() / h2) as usize
            }
            Preset::TaylorGreen => ((2.0 * PI) * (2.0 * PI) / h2) as usize,
            Preset::Ellipse(e, _) => (PI * e.a * e.b / h2) as usize,
            Preset::Merger { blobs } => blobs
                .iter()
                .map(|b| (PI * 49.0 * b.sigma * b.sigma / h2) as usize)
                .sum(),
            Preset::RandomBlobs { n, .. } => *n,
        };
        // Particles: x, y, Gamma, RK registers and rates (9 arrays); the grid:
        // about 4 arrays of 2x padded nodes per particle.
        Estimate {
            particles,
            state_bytes: particles as u64 * 8 * (9 + 16),
        }
    }

    fn seconds_per_particle_step(&self) -> f64 {
        match self.cfg.method {
            // Measured: ~0.28 s per RK3 step of 7.9e5 particles on 2 threads.
            VelocityMethod::Vic => 7e-7,
            VelocityMethod::Fast { .. } => 1.2e-5,
            VelocityMethod::Direct { .. } => 3.0 * self.estimate().particles as f64 / 3e8,
        }
    }

    fn build(self: Box<Self>) -> Box<dyn Solver> {
        match self.build_solver() {
            Ok(inner) => {
                let initial = inner.diagnostics();
                Box::new(Vortex2d {
                    scene: *self,
                    inner: Mutex::new(inner),
                    failure: None,
                    stable_dt: f64::NAN,
                    lcfl_used: 0.0,
                    initial_circulation: initial.circulation,
                })
            }
            Err(e) => Box::new(Vortex2d::failed(*self, e)),
        }
    }
}

/// The `vortex2d` solver: a [`VortexSolver2`] behind the [`Solver`] trait.
pub struct Vortex2d {
    scene: VortexScene,
    /// Velocity and energy evaluations need `&mut` (grids, plans): a mutex
    /// lets `snapshot` and `diagnostics` run on `&self`.
    inner: Mutex<VortexSolver2>,
    failure: Option<Failure>,
    stable_dt: f64,
    lcfl_used: f64,
    initial_circulation: f64,
}

fn failure_of(g: &GuardFailure) -> Failure {
    let check = match g {
        GuardFailure::NonFinite { .. } => "non_finite",
        GuardFailure::CirculationDrift { .. } => "circulation_drift",
        GuardFailure::VorticityGrowth { .. } => "vorticity_growth",
        GuardFailure::EnstrophyGrowth { .. } => "enstrophy_growth",
        GuardFailure::ImpulseDrift { .. } => "impulse_drift",
        GuardFailure::OverlapLost { .. } => "overlap_lost",
        GuardFailure::GridTooLarge { .. } => "grid_too_large",
        GuardFailure::TooManyParticles { .. } => "too_many_particles",
        GuardFailure::ParticlesOutsideGrid { .. } => "particles_outside_grid",
        GuardFailure::DiffusionLimitExceeded { .. } => "diffusion_limit",
        GuardFailure::InvalidTimeStep { .. } => "time_step",
    };
    Failure {
        check,
        detail: g.to_string(),
    }
}

impl Vortex2d {
    fn failed(scene: VortexScene, why: String) -> Self {
        let cfg = scene.cfg;
        let empty = VortexSolver2::new(cfg, Vec::new(), Vec::new(), Vec::new())
            .expect("an empty set is valid");
        Vortex2d {
            scene,
            inner: Mutex::new(empty),
            failure: Some(Failure {
                check: "setup",
                detail: why,
            }),
            stable_dt: f64::NAN,
            lcfl_used: 0.0,
            initial_circulation: 0.0,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VortexSolver2> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn refresh_dt(&mut self) {
        let r = self
            .inner
            .get_mut()
            .unwrap_or_else(|e| e.into_inner())
            .stable_dt();
        match r {
            Ok(s) => self.stable_dt = s.dt,
            Err(g) => self.failure = Some(failure_of(&g)),
        }
    }

    /// Relative L2 error of the particle vorticity against the exact
    /// solution, where the preset has one.
    pub fn error_l2(&self) -> Option<f64> {
        let inner = self.lock();
        let t = inner.time();
        self.scene.exact_omega(0.0, 0.0, t)?;
        let vol = inner.particle_volume();
        let (mut num, mut den) = (0.0, 0.0);
        for ((&x, &y), &g) in inner.x().iter().zip(inner.y()).zip(inner.gamma()) {
            let exact = self
                .scene
                .exact_omega(x, y, t)
                .expect("exact solution exists");
            num += (g / vol - exact).powi(2);
            den += exact * exact;
        }
        Some(if den > 0.0 {
            (num / den).sqrt()
        } else {
            num.sqrt()
        })
    }
}

impl Solver for Vortex2d {
    fn time(&self) -> f64 {
        self.lock().time()
    }

    fn n_particles(&self) -> usize {
        self.lock().len()
    }

    fn stable_dt(&self) -> f64 {
        if self.stable_dt.is_nan() {
            // Built but not yet stepped: the limit needs one evaluation.
            return match self.lock().stable_dt() {
                Ok(s) => s.dt,
                Err(_) => f64::NAN,
            };
        }
        self.stable_dt
    }

    /// Cost: one velocity evaluation per RK3 stage (VIC: P2M 16 nodes per
    /// particle, two FFTs of the padded grid, M2P; direct: N^2; fmm: O(N)),
    /// and one remeshing (16 nodes per particle).
    fn step(&mut self, dt: f64) {
        if self.failure.is_some() {
            return;
        }
        let report = self
            .inner
            .get_mut()
            .unwrap_or_else(|e| e.into_inner())
            .step(dt);
        match report {
            Ok(r) => {
                self.lcfl_used = r.lcfl_number;
                self.refresh_dt();
            }
            Err(g) => self.failure = Some(failure_of(&g)),
        }
    }

    fn snapshot(&self, fields: &[String]) -> Frame {
        let mut inner = self.lock();
        let n = inner.len();
        let vol = inner.particle_volume();
        let mut out = Vec::new();
        let (mut u, mut v) = (Vec::new(), Vec::new());
        if fields.iter().any(|f| f == "u" || f == "v") {
            if let Ok((uu, vv)) = inner.velocity() {
                (u, v) = (uu.to_vec(), vv.to_vec());
            } else {
                (u, v) = (vec![f64::NAN; n], vec![f64::NAN; n]);
            }
        }
        let mut grids = Vec::new();
        for name in fields {
            let values = match name.as_str() {
                "id" => (0..n).map(|i| i as f64).collect(),
                "omega" => inner.gamma().iter().map(|g| g / vol).collect(),
                "gamma" => inner.gamma().to_vec(),
                "u" => u.clone(),
                "v" => v.clone(),
                "grid_omega" => {
                    if let Ok((g, values)) = inner.grid_vorticity() {
                        grids.push(GridField {
                            name: "omega".into(),
                            origin: [g.x0, g.y0],
                            spacing: [g.h, g.h],
                            nx: g.nx,
                            ny: g.ny,
                            values: values.to_vec(),
                        });
                    }
                    continue;
                }
                other => unreachable!("field {other} was validated"),
            };
            out.push((name.clone(), values));
        }
        Frame {
            t: inner.time(),
            dim: 2,
            positions: vec![inner.x().to_vec(), inner.y().to_vec()],
            fields: out,
            grids,
        }
    }

    fn diagnostics(&self) -> Diagnostics {
        let mut d = Diagnostics::default();
        let (energy_and, fast) = {
            let mut inner = self.lock();
            let d = inner
                .diagnostics_with_energy()
                .unwrap_or_else(|_| inner.diagnostics());
            (d, inner.fast_stats())
        };
        if let Some(f) = fast {
            d.count("tree_depth", f.depth as u64)
                .count("tree_leaves", f.leaves as u64)
                .count("expansion_order", f.order as u64)
                .count("near_pairs", f.near_pairs as u64);
        }
        d.num("circulation", energy_and.circulation)
            .num(
                "circulation_drift",
                energy_and.circulation - self.initial_circulation,
            )
            .num("linear_impulse_x", energy_and.linear_impulse[0])
            .num("linear_impulse_y", energy_and.linear_impulse[1])
            .num("angular_impulse", energy_and.angular_impulse)
            .num("enstrophy", energy_and.enstrophy)
            .num("max_omega", energy_and.max_vorticity)
            .num("lcfl", self.lcfl_used);
        if let Some(e) = energy_and.overlap_error {
            d.num("overlap_error", e);
        }
        if let Some(e) = energy_and.energy {
            d.num("energy", e);
        }
        if let Some(e) = self.error_l2() {
            d.num("error_l2", e);
        }
        let method = match self.scene.cfg.method {
            VelocityMethod::Vic => "vic",
            VelocityMethod::Direct { .. } => "direct",
            VelocityMethod::Fast { treecode: true, .. } => "treecode",
            VelocityMethod::Fast { .. } => "fmm",
        };
        d.text("velocity", method);
        if let Domain::FreeSpace = self.scene.cfg.domain {
            d.text("domain", "free_space");
        } else {
            d.text("domain", "periodic");
        }
        d
    }

    fn check(&self) -> Result<(), Failure> {
        match &self.failure {
            Some(f) => Err(f.clone()),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solvers::driver::{run, Outcome, Plan};
    use std::sync::atomic::AtomicBool;

    fn scene(preset: &str, rest: &str) -> Scene {
        Scene::parse(&format!(
            "name = \"t\"\nsolver = \"vortex2d\"\npreset = \"{preset}\"\n{rest}"
        ))
        .unwrap()
    }

    fn run_to_end(s: &Scene, fields: &[&str]) -> (Outcome, Vec<(Frame, Diagnostics)>) {
        let configured = configure(s).unwrap();
        let mut solver = configured.build();
        let plan = Plan {
            frame_times: s.frame_times(),
            dt: s.time.dt,
            fields: fields.iter().map(|f| f.to_string()).collect(),
        };
        let mut frames = Vec::new();
        let r = run(
            solver.as_mut(),
            &plan,
            &mut frames,
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        (r.outcome, frames)
    }

    #[test]
    fn lamb_oseen_through_the_adapter_converges_at_second_order() {
        // Core radius 1 at t = 0, dt = h / 2: space and time errors both O(h^2).
        let errs: Vec<f64> = [0.25, 0.125, 0.0625]
            .iter()
            .map(|h| {
                let s = scene(
                    "lamb_oseen",
                    &format!("[params]\nnu = 0.01\nt0 = 25\n[resolution]\nh = {h}\n[time]\nend = 2.0\ndt = {}\n", h / 2.0),
                );
                let (outcome, frames) = run_to_end(&s, &["omega"]);
                assert_eq!(outcome, Outcome::Completed);
                frames.last().unwrap().1.get("error_l2").unwrap()
            })
            .collect();
        let o1 = (errs[0] / errs[1]).log2();
        let o2 = (errs[1] / errs[2]).log2();
        assert!(
            o1 >= 1.8 && o2 >= 1.8,
            "Lamb-Oseen error_l2 {errs:?}: orders {o1:.2}, {o2:.2}"
        );
    }

    #[test]
    fn fmm_and_treecode_runs_match_the_direct_run_within_the_tolerance() {
        let base = "[params]\nseparation = 1.0\nsigma = 0.3\n[resolution]\nh = 0.1\n[time]\nend = 0.2\ndt = 0.05\n";
        let omega = |velocity: &str| {
            let s = scene(
                "vortex_merger",
                &format!("{base}[method]\nvelocity = \"{velocity}\"\ntolerance = 1e-9\n"),
            );
            let (outcome, frames) = run_to_end(&s, &["omega", "u"]);
            assert_eq!(outcome, Outcome::Completed, "{velocity}");
            frames.last().unwrap().clone()
        };
        let direct = omega("direct").0;
        for fast in ["fmm", "treecode"] {
            let (f, d) = omega(fast);
            assert_eq!(
                f.len(),
                direct.len(),
                "{fast}: same particles after remeshing"
            );
            let du = f
                .field("u")
                .unwrap()
                .iter()
                .zip(direct.field("u").unwrap())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let umax = direct
                .field("u")
                .unwrap()
                .iter()
                .map(|a| a.abs())
                .fold(0.0, f64::max);
            assert!(
                du <= 1e-7 * umax,
                "{fast}: max velocity difference {du:e} against max|u| {umax:e}"
            );
            let depth = d.get("tree_depth").unwrap();
            let order = d.get("expansion_order").unwrap();
            assert!(
                depth >= 1.0 && order >= 10.0,
                "{fast}: depth {depth}, order {order}"
            );
        }
    }

    #[test]
    fn inviscid_circulation_is_conserved_to_round_off() {
        // No cut-off: remeshing drops nothing, and M4' conserves circulation exactly.
        let s = scene(
            "elliptical_vortex",
            "[params]\nratio = 2.0\n[resolution]\nh = 0.05\n[time]\nend = 1.0\n[method]\ncutoff = 0.0\n",
        );
        let (outcome, frames) = run_to_end(&s, &["omega"]);
        assert_eq!(outcome, Outcome::Completed);
        let d = &frames.last().unwrap().1;
        let c0 = frames[0].1.get("circulation").unwrap();
        let drift = d.get("circulation_drift").unwrap();
        assert!(
            drift.abs() < 1e-12 * c0.abs().max(1.0),
            "circulation drift {drift:e}"
        );
        assert!(d.get("energy").is_some() && d.get("lcfl").unwrap() > 0.0);
    }

    #[test]
    fn a_step_far_beyond_the_lagrangian_cfl_is_reported_by_the_guard() {
        let s = scene(
            "vortex_merger",
            "[resolution]\nh = 0.1\n[time]\nend = 20.0\nlcfl = 20.0\n",
        );
        let (outcome, _) = run_to_end(&s, &[]);
        match outcome {
            Outcome::Failed { failure, .. } => assert!(
                [
                    "impulse_drift",
                    "vorticity_growth",
                    "enstrophy_growth",
                    "grid_too_large"
                ]
                .contains(&failure.check),
                "{failure}"
            ),
            other => panic!("lcfl 20 should fail, got {other:?}"),
        }
    }

    #[test]
    fn random_blobs_and_grid_output() {
        let s = scene(
            "random_blobs",
            "[params]\nn = 300\ndistribution = \"gaussian_clusters\"\n[time]\nend = 0\n",
        );
        let (outcome, frames) = run_to_end(&s, &["gamma", "grid_omega"]);
        assert_eq!(outcome, Outcome::Completed);
        let f = &frames[0].0;
        assert_eq!(f.len(), 300);
        assert!(f
            .field("gamma")
            .unwrap()
            .iter()
            .all(|g| (-1.0..=1.0).contains(g)));
        assert_eq!(f.grids.len(), 1);
        assert_eq!(f.grids[0].values.len(), f.grids[0].nx * f.grids[0].ny);
    }

    #[test]
    fn bad_keys_are_named() {
        let s = scene(
            "taylor_green",
            "[method]\nvelocity = \"direct\"\nspin = 1\n[time]\nend = 1\n",
        );
        let e = VortexScene::from_scene(&s).unwrap_err();
        assert!(e.names("method.velocity") && e.names("method.spin"), "{e}");
        let s = scene(
            "lamb_oseen",
            "[params]\nnu = -1\n[time]\nend = 1\ndt = 10\n[output]\nfields = [\"rho\"]\n",
        );
        let e = VortexScene::from_scene(&s).unwrap_err();
        assert!(e.names("params.nu") && e.names("output.fields[0]"), "{e}");
    }
}
