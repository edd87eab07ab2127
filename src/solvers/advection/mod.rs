//! `advect2d`: a passive scalar carried by particles in a prescribed flow
//! (Example 3 of the course notes). Particles move with `dx/dt = u(x, t)`
//! and keep their value of `c`: transport is exact along trajectories, so
//! the only error is the time integrator's, and the scalar never diffuses.
//!
//! Presets (on the unit square):
//! - `solid_rotation`: a disk of radius `radius` at `center` in rigid
//!   rotation about `axis`, one revolution per `period`.
//! - `single_vortex`: the same disk in LeVeque's reversing deformation flow
//!   of period `period` (default 8); every particle is back at its start at
//!   `t = period`.
//!
//! `params.region = "domain"` (default) seeds the whole unit square with
//! `c` = 1 inside the disk and 0 outside; `"disk"` seeds the disk alone.
pub mod flows;
pub mod flows3d;

use rayon::prelude::*;

use self::flows::{norm2, Flow2d, SingleVortex, SolidRotation};
use super::{select_fields, Configured, Diagnostics, Estimate, Failure, Frame, Solver};
use crate::core::integrators::{Integrator, LowStorageRk};
use crate::scene::{Bound, Errors, Scene, SceneError, TableReader};

/// Presets of `advect2d`.
pub const PRESETS: &[&str] = &["solid_rotation", "single_vortex"];
/// Fields a frame may carry.
pub const FIELDS: &[&str] = &["id", "c", "u", "v"];
/// Default Lagrangian CFL number `dt max|grad u|`: small, because a
/// passive-transport run's only error is the integrator's.
pub const DEFAULT_LCFL: f64 = 0.03;
/// Default particle spacing.
pub const DEFAULT_H: f64 = 0.01;
/// The guard's LCFL bound: beyond it explicit Runge-Kutta schemes are
/// unstable for rotation.
pub const MAX_LCFL: f64 = 2.0;
/// The guard's bound on the drift of a conserved trajectory quantity
/// (distance to the rotation axis), in units of `h`.
pub const MAX_DRIFT: f64 = 1.0;

#[derive(Debug, Clone)]
enum FlowSpec {
    Rotation(SolidRotation),
    Vortex(SingleVortex),
}

/// A validated `advect2d` scene.
#[derive(Debug, Clone)]
pub struct AdvectConfig {
    flow: FlowSpec,
    center: [f64; 2],
    radius: f64,
    whole_domain: bool,
    h: f64,
    lcfl: f64,
    integrator: Integrator,
    fields: Vec<String>,
}

/// Reads the `advect2d` part of a scene.
pub fn configure(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    Ok(Box::new(AdvectConfig::from_scene(scene)?))
}

impl AdvectConfig {
    /// Validates `[params]`, `[method]` and the output fields.
    pub fn from_scene(scene: &Scene) -> Result<Self, SceneError> {
        let errors = Errors::default();
        let p = TableReader::new("params", &scene.params, &errors);
        let flow = match scene.preset.as_str() {
            "solid_rotation" => Some(FlowSpec::Rotation(SolidRotation {
                axis: p.array("axis", [0.5, 0.5]),
                period: p.f64("period", 1.0, Bound::Positive),
            })),
            "single_vortex" => Some(FlowSpec::Vortex(SingleVortex {
                period: p.f64("period", 8.0, Bound::Positive),
            })),
            other => {
                errors.push(
                    "preset",
                    format!(
                        "unknown preset \"{other}\" for advect2d; expected one of {}",
                        PRESETS.join(", ")
                    ),
                );
                None
            }
        };
        let center = p.array("center", [0.5, 0.75]);
        let radius = p.f64("radius", 0.15, Bound::Within(1e-6, 0.5));
        let whole_domain = p.choice("region", "domain", &["domain", "disk"]) == "domain";
        p.finish();
        TableReader::new("method", &scene.method, &errors).finish();
        let fields = select_fields(scene.output.fields.as_ref(), FIELDS, &["id", "c"], &errors);
        let h = scene.h.unwrap_or(DEFAULT_H);
        if h < 1e-4 {
            errors.push(
                "resolution.h",
                format!("must be >= 1e-4 for advect2d, got {h}"),
            );
        }
        let config = flow.map(|flow| AdvectConfig {
            flow,
            center,
            radius,
            whole_domain,
            h,
            lcfl: scene.time.lcfl.unwrap_or(DEFAULT_LCFL),
            integrator: scene.time.integrator,
            fields,
        });
        errors
            .into_result(config)
            .map(|c| c.expect("a preset when there is no error"))
    }

    fn flow(&self) -> Box<dyn Flow2d> {
        match &self.flow {
            FlowSpec::Rotation(f) => Box::new(f.clone()),
            FlowSpec::Vortex(f) => Box::new(f.clone()),
        }
    }

    fn inside(&self, x: f64, y: f64) -> bool {
        let (dx, dy) = (x - self.center[0], y - self.center[1]);
        dx * dx + dy * dy <= self.radius * self.radius
    }

    /// Lattice nodes `((i + 1/2) h, (j + 1/2) h)` of the unit square, the
    /// seeded ones only.
    fn seeds(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        let n = (1.0 / self.h).round().max(1.0) as usize;
        let h = 1.0 / n as f64;
        (0..n).flat_map(move |j| {
            (0..n).filter_map(move |i| {
                let (x, y) = ((i as f64 + 0.5) * h, (j as f64 + 0.5) * h);
                (self.whole_domain || self.inside(x, y)).then_some((x, y))
            })
        })
    }
}

impl Configured for AdvectConfig {
    fn fields(&self) -> &[String] {
        &self.fields
    }

    fn estimate(&self) -> Estimate {
        let particles = self.seeds().count();
        // x, y, x0, y0, c and two stages of scratch per coordinate.
        Estimate {
            particles,
            state_bytes: particles as u64 * 9 * 8,
        }
    }

    fn initial_dt(&self) -> Option<f64> {
        // The flows' largest pattern gradient over the unit square.
        let grad_max = match &self.flow {
            FlowSpec::Rotation(r) => norm2(r.pattern_gradient(0.0, 0.0)),
            FlowSpec::Vortex(_) => 2.0 * std::f64::consts::PI,
        };
        Some(self.lcfl / grad_max)
    }

    fn seconds_per_particle_step(&self) -> f64 {
        // Three stages of a few transcendentals: measured ~1.5e-7 s on one core.
        1.5e-7
    }

    fn build(self: Box<Self>) -> Box<dyn Solver> {
        Box::new(Advect2d::new(*self))
    }
}

/// The `advect2d` state: particle positions, their start positions and `c`,
/// as structures of arrays.
pub struct Advect2d {
    config: AdvectConfig,
    flow: Box<dyn Flow2d>,
    t: f64,
    pos: [Vec<f64>; 2],
    start: [Vec<f64>; 2],
    c: Vec<f64>,
    rk: LowStorageRk<2>,
    /// Largest pattern gradient over the particles (the flows' time factor
    /// is at most 1, so this bounds |grad u| at every time).
    grad_max: f64,
    last_dt: f64,
}

impl Advect2d {
    /// Seeds the particles of `config`.
    pub fn new(config: AdvectConfig) -> Self {
        let (xs, ys): (Vec<f64>, Vec<f64>) = config.seeds().unzip();
        let c = xs
            .iter()
            .zip(&ys)
            .map(|(&x, &y)| if config.inside(x, y) { 1.0 } else { 0.0 })
            .collect();
        let flow = config.flow();
        let grad_max = xs
            .par_iter()
            .zip(ys.par_iter())
            .map(|(&x, &y)| norm2(flow.pattern_gradient(x, y)))
            .reduce(|| 0.0, f64::max);
        Advect2d {
            rk: LowStorageRk::new(config.integrator),
            config,
            flow,
            t: 0.0,
            start: [xs.clone(), ys.clone()],
            pos: [xs, ys],
            c,
            grad_max,
            last_dt: 0.0,
        }
    }

    fn velocities(&self) -> (Vec<f64>, Vec<f64>) {
        self.pos[0]
            .par_iter()
            .zip(self.pos[1].par_iter())
            .map(|(&x, &y)| self.flow.velocity(x, y, self.t))
            .unzip()
    }

    /// Root-mean-square and largest distance of the particles from their
    /// exact positions, where the exact positions are known at this time.
    pub fn position_error(&self) -> Option<(f64, f64)> {
        self.flow.exact(0.0, 0.0, self.t)?;
        let n = self.pos[0].len();
        let (sum, max) = (0..n)
            .into_par_iter()
            .map(|i| {
                let (ex, ey) = self
                    .flow
                    .exact(self.start[0][i], self.start[1][i], self.t)
                    .expect("exact positions are known at this time");
                let d2 = (self.pos[0][i] - ex).powi(2) + (self.pos[1][i] - ey).powi(2);
                (d2, d2)
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1.max(b.1)));
        Some(((sum / n.max(1) as f64).sqrt(), max.sqrt()))
    }
}

impl Solver for Advect2d {
    fn time(&self) -> f64 {
        self.t
    }

    fn n_particles(&self) -> usize {
        self.c.len()
    }

    fn stable_dt(&self) -> f64 {
        if self.grad_max > 0.0 {
            self.config.lcfl / self.grad_max
        } else {
            f64::INFINITY
        }
    }

    /// Cost: one velocity evaluation (a few transcendentals) per particle per stage.
    fn step(&mut self, dt: f64) {
        let flow = &*self.flow;
        self.rk.step(self.t, dt, &mut self.pos, |t, pos, out| {
            let [u, v] = out;
            u.par_iter_mut()
                .zip(v.par_iter_mut())
                .zip(pos[0].par_iter().zip(pos[1].par_iter()))
                .for_each(|((u, v), (&x, &y))| (*u, *v) = flow.velocity(x, y, t));
        });
        self.t += dt;
        self.last_dt = dt;
    }

    fn snapshot(&self, fields: &[String]) -> Frame {
        let needs_velocity = fields.iter().any(|f| f == "u" || f == "v");
        let (u, v) = if needs_velocity {
            self.velocities()
        } else {
            (Vec::new(), Vec::new())
        };
        let fields = fields
            .iter()
            .map(|name| {
                let values = match name.as_str() {
                    "id" => (0..self.c.len()).map(|i| i as f64).collect(),
                    "c" => self.c.clone(),
                    "u" => u.clone(),
                    "v" => v.clone(),
                    other => unreachable!("field {other} was validated"),
                };
                (name.clone(), values)
            })
            .collect();
        Frame {
            t: self.t,
            dim: 2,
            positions: vec![self.pos[0].clone(), self.pos[1].clone()],
            fields,
            grids: Vec::new(),
        }
    }

    fn diagnostics(&self) -> Diagnostics {
        let mut d = Diagnostics::default();
        let h = 1.0 / (1.0 / self.config.h).round().max(1.0);
        let (u, v) = self.velocities();
        let max_speed = u
            .par_iter()
            .zip(v.par_iter())
            .map(|(u, v)| (u * u + v * v).sqrt())
            .reduce(|| 0.0, f64::max);
        d.num("c_integral", self.c.iter().sum::<f64>() * h * h)
            .num("max_speed", max_speed)
            .num("lcfl", self.last_dt * self.grad_max)
            .text("integrator", self.config.integrator.name());
        if let Some((l2, max)) = self.position_error() {
            d.num("error_l2", l2).num("error_max", max);
        }
        d
    }

    fn check(&self) -> Result<(), Failure> {
        let lcfl = self.last_dt * self.grad_max;
        if lcfl > MAX_LCFL {
            return Err(Failure {
                check: "lcfl",
                detail: format!(
                    "lcfl {lcfl:.3} > {MAX_LCFL} at t = {:.6}: the step is beyond the integrator's stability limit",
                    self.t
                ),
            });
        }
        let margin = self.config.h;
        let square = self.flow.keeps_unit_square();
        let flow = &*self.flow;
        let (pos, start) = (&self.pos, &self.start);
        let outside = |x: f64, y: f64| {
            square && (x < -margin || x > 1.0 + margin || y < -margin || y > 1.0 + margin)
        };
        // Largest drift of the flow's conserved quantity, as a fraction of h.
        let bad = (0..self.c.len()).into_par_iter().find_any(|&i| {
            let (x, y) = (pos[0][i], pos[1][i]);
            if !(x.is_finite() && y.is_finite()) {
                return true;
            }
            if outside(x, y) {
                return true;
            }
            match (
                flow.conserved(x, y),
                flow.conserved(start[0][i], start[1][i]),
            ) {
                (Some(now), Some(then)) => (now - then).abs() > MAX_DRIFT * margin,
                _ => false,
            }
        });
        if let Some(i) = bad {
            let (x, y) = (self.pos[0][i], self.pos[1][i]);
            let (check, what) = if !(x.is_finite() && y.is_finite()) {
                ("non_finite", "is not finite")
            } else if outside(x, y) {
                ("left_domain", "left the unit square")
            } else {
                (
                    "invariant_drift",
                    "drifted off its trajectory by more than h",
                )
            };
            return Err(Failure {
                check,
                detail: format!(
                    "particle {i} at ({x:.4}, {y:.4}) {what} at t = {:.6}",
                    self.t
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solvers::driver::{run, Outcome, Plan};
    use std::sync::atomic::AtomicBool;

    fn scene(preset: &str, extra: &str) -> Scene {
        Scene::parse(&format!(
            "name = \"t\"\nsolver = \"advect2d\"\npreset = \"{preset}\"\n{extra}"
        ))
        .unwrap()
    }

    fn solver(preset: &str, time: &str, h: f64) -> Advect2d {
        let s = scene(
            preset,
            &format!("[resolution]\nh = {h}\n[params]\nregion = \"disk\"\n[time]\n{time}"),
        );
        Advect2d::new(AdvectConfig::from_scene(&s).unwrap())
    }

    /// Largest distance from the start after one period with fixed `dt`.
    fn return_error(integrator: &str, dt: f64) -> f64 {
        let mut s = solver(
            "single_vortex",
            &format!("end = 8.0\nintegrator = \"{integrator}\""),
            0.02,
        );
        let plan = Plan {
            frame_times: vec![0.0, 8.0],
            dt: Some(dt),
            fields: vec![],
        };
        let mut frames = Vec::new();
        let report = run(
            &mut s,
            &plan,
            &mut frames,
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(report.outcome, Outcome::Completed);
        s.position_error().expect("exact at t = T").1
    }

    #[test]
    fn rk3_converges_at_third_order_on_the_single_vortex() {
        let dts = [0.08, 0.04, 0.02];
        let errs: Vec<f64> = dts.iter().map(|&dt| return_error("rk3", dt)).collect();
        let o1 = (errs[0] / errs[1]).log2();
        let o2 = (errs[1] / errs[2]).log2();
        assert!(
            o1 > 2.7 && o2 > 2.8,
            "RK3 return errors {errs:?} give orders {o1:.2}, {o2:.2}; expected 3"
        );
    }

    /// Largest position error after a quarter turn of rigid rotation.
    fn rotation_error(integrator: &str, dt: f64) -> f64 {
        let mut s = solver(
            "solid_rotation",
            &format!("end = 0.25\nintegrator = \"{integrator}\""),
            0.05,
        );
        let plan = Plan {
            frame_times: vec![0.0, 0.25],
            dt: Some(dt),
            fields: vec![],
        };
        run(
            &mut s,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        s.position_error().unwrap().1
    }

    /// The reversing flow favours even-order schemes at t = T (their errors
    /// cancel on the way back), so the lower orders are measured on rotation.
    #[test]
    fn every_integrator_converges_at_its_order_on_rotation() {
        for (integrator, order) in [("euler", 1.0), ("rk2", 2.0), ("rk3", 3.0)] {
            let (e1, e2) = (
                rotation_error(integrator, 0.0025),
                rotation_error(integrator, 0.00125),
            );
            let measured = (e1 / e2).log2();
            assert!(
                (measured - order).abs() < 0.15,
                "{integrator}: errors {e1:e}, {e2:e}, order {measured:.3}, expected {order}"
            );
        }
    }

    #[test]
    fn default_step_returns_every_particle_within_1e5() {
        let mut s = solver("single_vortex", "end = 8.0", 0.01);
        let plan = Plan {
            frame_times: vec![0.0, 4.0, 8.0],
            dt: None,
            fields: vec!["id".into(), "c".into()],
        };
        let mut frames = Vec::new();
        run(
            &mut s,
            &plan,
            &mut frames,
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        let (_, max) = s.position_error().unwrap();
        assert!(max < 1e-5, "largest return error {max:e}");
        // Halfway the disk is stretched far from its start.
        let mid = &frames[1].0;
        let moved = (0..mid.len())
            .map(|i| (mid.positions[0][i] - frames[0].0.positions[0][i]).abs())
            .fold(0.0, f64::max);
        assert!(
            moved > 0.1,
            "the flow should deform the disk, moved {moved}"
        );
        assert!(frames[2].1.get("error_max").unwrap() < 1e-5);
    }

    #[test]
    fn solid_rotation_matches_the_exact_rotation() {
        let mut s = solver("solid_rotation", "end = 0.3", 0.02);
        let plan = Plan {
            frame_times: vec![0.0, 0.3],
            dt: None,
            fields: vec!["u".into()],
        };
        run(
            &mut s,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        let (l2, max) = s.position_error().unwrap();
        assert!(
            max < 2e-6 && l2 <= max,
            "rotation error l2 {l2:e} max {max:e}"
        );
    }

    #[test]
    fn the_guard_reports_a_step_beyond_stability() {
        let mut s = solver("solid_rotation", "end = 1.0", 0.05);
        let plan = Plan {
            frame_times: vec![0.0, 1.0],
            dt: Some(0.4), // lcfl = 0.4 * 2 pi = 2.5
            fields: vec![],
        };
        let r = run(
            &mut s,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        match r.outcome {
            Outcome::Failed { failure, step, .. } => {
                assert_eq!(failure.check, "lcfl", "{failure}");
                assert_eq!(step, 1);
            }
            other => panic!("expected the lcfl guard to fire, got {other:?}"),
        }
    }

    #[test]
    fn the_guard_reports_euler_spiralling_off_the_circle() {
        // Forward Euler grows every radius by sqrt(1 + (w dt)^2) per step.
        let mut s = solver("solid_rotation", "end = 2.0\nintegrator = \"euler\"", 0.05);
        let plan = Plan {
            frame_times: vec![0.0, 2.0],
            dt: Some(0.02), // lcfl 0.126: stable for RK3, not for Euler
            fields: vec![],
        };
        let r = run(
            &mut s,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        match r.outcome {
            Outcome::Failed { failure, .. } => {
                assert_eq!(failure.check, "invariant_drift", "{failure}")
            }
            other => panic!("expected the drift guard to fire, got {other:?}"),
        }
        // The same step with RK3 stays on the circle.
        let mut s = solver("solid_rotation", "end = 2.0", 0.05);
        let r = run(
            &mut s,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(r.outcome, Outcome::Completed);
    }

    #[test]
    fn bad_params_and_fields_name_their_keys() {
        let s = scene(
            "single_vortex",
            "[params]\nperiod = -2\nwobble = 1\n[output]\nfields = [\"c\", \"rho\"]\n[time]\nend = 1",
        );
        let e = AdvectConfig::from_scene(&s).unwrap_err();
        let text = e.to_string();
        assert!(e.names("params.period"), "{text}");
        assert!(text.contains("params.wobble: unknown key"), "{text}");
        assert!(
            text.contains("output.fields[1]: unknown field \"rho\""),
            "{text}"
        );
        let s = scene("spiral", "[time]\nend = 1");
        assert!(AdvectConfig::from_scene(&s).unwrap_err().names("preset"));
    }
}
