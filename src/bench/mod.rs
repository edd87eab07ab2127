//! `partiflow bench`: speed against accuracy, and stability where methods
//! fail.
//!
//! `accuracy` runs every method on every preset that has an exact or
//! published reference, sweeping resolution (and tolerances where a method
//! has one), timing each run and measuring its error; it fits the
//! convergence order of each sweep. `stability` sweeps the knob that breaks
//! each method (time step past its limit, remeshing off, ...) and
//! classifies every run as `stable`, `inaccurate` or `failed`. Both write
//! CSV, JSON and charts (see [`charts`]).
pub mod cases;
pub mod charts;

use std::io::{self, Write};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde::Serialize;

use crate::jobs::validate;
use crate::scene::SceneError;
use crate::solvers::driver::{self, FrameSink, Outcome, Plan};
use crate::solvers::{Diagnostics, Frame};

/// Errors of a benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A case's scene is invalid (a bug in the case table).
    #[error("case {case}: invalid scene: {error}")]
    Scene {
        /// The case.
        case: String,
        /// What was wrong.
        error: SceneError,
    },
    /// Writing results failed.
    #[error("writing results: {0}")]
    Io(#[from] io::Error),
    /// A chart could not be drawn.
    #[error("drawing {path}: {message}")]
    Chart {
        /// The chart file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// One sweep of a method over a resolution-like variable.
#[derive(Debug, Clone)]
pub struct Sweep {
    /// Case name (the reference problem), e.g. `single_vortex`.
    pub case: &'static str,
    /// Solver family.
    pub solver: &'static str,
    /// Method within the family (integrator, velocity method, ...).
    pub method: String,
    /// Diagnostic read from the final frame as the error (or, with
    /// `measure`, the name of the error it computes).
    pub error_key: &'static str,
    /// The error as a function of the run's frames `(t, diagnostics)`, for
    /// errors that no single frame holds (e.g. a front against measured
    /// points over time); `None`: the final frame's `error_key`.
    pub measure: Option<Measure>,
    /// Name of the swept variable (`h`, `lcfl`, `tolerance`).
    pub variable: &'static str,
    /// Expected convergence order range (slope of log error against log variable).
    pub expected_order: Option<(f64, f64)>,
    /// The runs: swept value, other knobs as text, and the scene.
    pub runs: Vec<(f64, String, String)>,
}

/// An error computed from all frames of a run.
pub type Measure = fn(&[(f64, Diagnostics)]) -> Option<f64>;

/// One timed run of an accuracy sweep.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyRow {
    /// The reference problem.
    pub case: String,
    /// Solver family.
    pub solver: String,
    /// Method.
    pub method: String,
    /// The swept variable's name.
    pub variable: String,
    /// Its value (the particle spacing where the variable is `h`).
    pub h: f64,
    /// Particles at the end.
    pub n_particles: u64,
    /// Steps taken.
    pub steps: u64,
    /// Wall-clock seconds of the run (building included).
    pub wall_s: f64,
    /// The error at the end.
    pub error: f64,
    /// Which diagnostic the error is.
    pub error_kind: String,
    /// Other knobs of the run.
    pub knobs: String,
}

/// The fitted convergence order of one sweep.
#[derive(Debug, Clone, Serialize)]
pub struct OrderFit {
    /// The reference problem.
    pub case: String,
    /// Method.
    pub method: String,
    /// Least-squares slope of log error against log variable.
    pub order: f64,
    /// The range the method should reach.
    pub expected: Option<(f64, f64)>,
}

impl OrderFit {
    /// True when the order is in its expected range (or none is expected).
    pub fn ok(&self) -> bool {
        self.expected
            .is_none_or(|(lo, hi)| self.order >= lo && self.order <= hi)
    }
}

/// Keeps each frame's time and diagnostics (not its particles).
#[derive(Default)]
struct History(Vec<(f64, Diagnostics)>);

impl FrameSink for History {
    fn write_frame(&mut self, frame: &Frame, d: &Diagnostics) -> io::Result<()> {
        self.0.push((frame.t, d.clone()));
        Ok(())
    }
}

/// Result of one benchmark run.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// How it ended.
    pub outcome: Outcome,
    /// Diagnostics of the last frame.
    pub diagnostics: Diagnostics,
    /// Time and diagnostics of every frame.
    pub history: Vec<(f64, Diagnostics)>,
    /// Steps taken.
    pub steps: u64,
    /// Wall-clock seconds, building included.
    pub wall_s: f64,
}

/// Runs a scene in-process from t = 0 to its end, with frames at 0, every
/// `output.every` if the scene sets it, and at the end.
pub fn run_scene(case: &str, text: &str) -> Result<RunResult, BenchError> {
    let started = Instant::now();
    let (scene, configured) = validate(text).map_err(|error| BenchError::Scene {
        case: case.to_string(),
        error,
    })?;
    let plan = Plan {
        frame_times: scene.frame_times(),
        dt: scene.time.dt,
        fields: Vec::new(),
    };
    let mut solver = configured.build();
    let mut sink = History::default();
    let report = driver::run(
        solver.as_mut(),
        &plan,
        &mut sink,
        &AtomicBool::new(false),
        &mut |_| {},
    )?;
    Ok(RunResult {
        outcome: report.outcome,
        diagnostics: sink.0.last().map(|f| f.1.clone()).unwrap_or_default(),
        history: sink.0,
        steps: report.steps,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Least-squares slope of `log y` against `log x` over the finite, positive points.
pub fn fit_order(xs: &[f64], ys: &[f64]) -> f64 {
    let pts: Vec<(f64, f64)> = xs
        .iter()
        .zip(ys)
        .filter(|(x, y)| **x > 0.0 && **y > 0.0 && y.is_finite())
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    let n = pts.len() as f64;
    if pts.len() < 2 {
        return f64::NAN;
    }
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    sxy / sxx
}

/// Runs every accuracy sweep; returns the rows and the fitted orders.
pub fn accuracy(
    quick: bool,
    progress: &mut dyn FnMut(&AccuracyRow),
) -> Result<(Vec<AccuracyRow>, Vec<OrderFit>), BenchError> {
    let mut rows = Vec::new();
    let mut fits = Vec::new();
    for sweep in cases::accuracy(quick) {
        let mut xs = Vec::new();
        let mut errs = Vec::new();
        for (value, knobs, scene) in &sweep.runs {
            let r = run_scene(sweep.case, scene)?;
            let error = match (&r.outcome, sweep.measure) {
                (Outcome::Completed, None) => {
                    r.diagnostics.get(sweep.error_key).unwrap_or(f64::NAN)
                }
                (Outcome::Completed, Some(m)) => m(&r.history).unwrap_or(f64::NAN),
                _ => f64::NAN,
            };
            let row = AccuracyRow {
                case: sweep.case.to_string(),
                solver: sweep.solver.to_string(),
                method: sweep.method.clone(),
                variable: sweep.variable.to_string(),
                h: *value,
                n_particles: r.diagnostics.get("n_particles").unwrap_or(0.0) as u64,
                steps: r.steps,
                wall_s: r.wall_s,
                error,
                error_kind: sweep.error_key.to_string(),
                knobs: knobs.clone(),
            };
            progress(&row);
            xs.push(*value);
            errs.push(error);
            rows.push(row);
        }
        fits.push(OrderFit {
            case: sweep.case.to_string(),
            method: sweep.method.clone(),
            order: fit_order(&xs, &errs),
            expected: sweep.expected_order,
        });
    }
    Ok((rows, fits))
}

/// How a stability run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Class {
    /// Ran to the end within the method's error bound.
    Stable,
    /// Ran to the end, but with its error past the bound.
    Inaccurate,
    /// A guard fired.
    Failed,
}

impl Class {
    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Class::Stable => "stable",
            Class::Inaccurate => "inaccurate",
            Class::Failed => "failed",
        }
    }
}

/// A sweep of the knob that breaks a method, at several resolutions.
#[derive(Debug, Clone)]
pub struct StabilitySweep {
    /// Solver family.
    pub solver: &'static str,
    /// Method.
    pub method: String,
    /// The knob (e.g. `lcfl`, `remesh`).
    pub knob: &'static str,
    /// Diagnostic compared with `bound`.
    pub error_key: &'static str,
    /// Largest error of an accurate run.
    pub bound: f64,
    /// Runs: knob value, resolution `h`, scene.
    pub runs: Vec<(f64, f64, String)>,
    /// The knob values the method's defaults use: these must be stable.
    pub defaults: Vec<f64>,
}

/// One stability run.
#[derive(Debug, Clone, Serialize)]
pub struct StabilityRow {
    /// Solver family.
    pub solver: String,
    /// Method.
    pub method: String,
    /// The knob's name.
    pub knob: String,
    /// Its value.
    pub value: f64,
    /// Resolution.
    pub h: f64,
    /// The classification.
    pub class: Class,
    /// The error at the end (NaN where the run failed).
    pub error: f64,
    /// The guard's message where it fired.
    pub failure: String,
    /// Wall-clock seconds.
    pub wall_s: f64,
}

/// Runs every stability sweep.
pub fn stability(
    quick: bool,
    progress: &mut dyn FnMut(&StabilityRow),
) -> Result<Vec<StabilityRow>, BenchError> {
    let mut rows = Vec::new();
    for sweep in cases::stability(quick) {
        for (value, h, scene) in &sweep.runs {
            let r = run_scene(sweep.solver, scene)?;
            let error = r.diagnostics.get(sweep.error_key).unwrap_or(f64::NAN);
            let (class, failure) = match &r.outcome {
                Outcome::Failed { failure, step, t } => (
                    Class::Failed,
                    format!("{failure} at step {step} (t = {t:.4})"),
                ),
                _ if error.is_nan() || error > sweep.bound => (Class::Inaccurate, String::new()),
                _ => (Class::Stable, String::new()),
            };
            let row = StabilityRow {
                solver: sweep.solver.to_string(),
                method: sweep.method.clone(),
                knob: sweep.knob.to_string(),
                value: *value,
                h: *h,
                class,
                error: if class == Class::Failed {
                    f64::NAN
                } else {
                    error
                },
                failure,
                wall_s: r.wall_s,
            };
            progress(&row);
            rows.push(row);
        }
    }
    Ok(rows)
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Writes `results.csv` and `results.json` of an accuracy run.
pub fn write_accuracy(
    dir: &Path,
    rows: &[AccuracyRow],
    fits: &[OrderFit],
) -> Result<(), BenchError> {
    std::fs::create_dir_all(dir)?;
    let mut csv = io::BufWriter::new(std::fs::File::create(dir.join("results.csv"))?);
    writeln!(
        csv,
        "case,solver,method,variable,h,n_particles,steps,wall_s,error,error_kind,knobs"
    )?;
    for r in rows {
        writeln!(
            csv,
            "{},{},{},{},{:e},{},{},{:.6},{:e},{},{}",
            csv_field(&r.case),
            r.solver,
            csv_field(&r.method),
            r.variable,
            r.h,
            r.n_particles,
            r.steps,
            r.wall_s,
            r.error,
            r.error_kind,
            csv_field(&r.knobs)
        )?;
    }
    csv.flush()?;
    let json = serde_json::json!({ "runs": rows, "orders": fits });
    std::fs::write(
        dir.join("results.json"),
        serde_json::to_string_pretty(&json).map_err(io::Error::other)?,
    )?;
    charts::accuracy_charts(dir, rows, fits)
}

/// Writes `stability.csv` and the stability maps.
pub fn write_stability(dir: &Path, rows: &[StabilityRow]) -> Result<(), BenchError> {
    std::fs::create_dir_all(dir)?;
    let mut csv = io::BufWriter::new(std::fs::File::create(dir.join("stability.csv"))?);
    writeln!(csv, "solver,method,knob,value,h,class,error,failure,wall_s")?;
    for r in rows {
        writeln!(
            csv,
            "{},{},{},{:e},{:e},{},{:e},{},{:.6}",
            r.solver,
            csv_field(&r.method),
            r.knob,
            r.value,
            r.h,
            r.class.as_str(),
            r.error,
            csv_field(&r.failure),
            r.wall_s
        )?;
    }
    csv.flush()?;
    std::fs::write(
        dir.join("stability.json"),
        serde_json::to_string_pretty(rows).map_err(io::Error::other)?,
    )?;
    charts::stability_charts(dir, rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fitted_orders_recover_power_laws() {
        let xs = [0.1, 0.05, 0.025];
        let ys: Vec<f64> = xs.iter().map(|x: &f64| 3.0 * x.powi(2)).collect();
        assert!((fit_order(&xs, &ys) - 2.0).abs() < 1e-12);
        assert!(fit_order(&[0.1], &[1.0]).is_nan());
        assert!(fit_order(&[0.1, 0.2], &[f64::NAN, 1.0]).is_nan());
    }

    #[test]
    fn csv_fields_are_quoted_when_needed() {
        assert_eq!(csv_field("a"), "a");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
    }
}
