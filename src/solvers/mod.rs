//! Method families behind one [`Solver`] trait, and the [`driver`] that runs
//! any of them from t = 0 to the scene's end, frame by frame.
//!
//! A solver is built from a validated [`Scene`] in two steps: [`configure`]
//! reads and checks the preset's `[params]`, `[method]` and output fields
//! (cheap, nothing allocated: this is what `partiflow validate` and
//! `SubmitJob` run), then [`Configured::build`] allocates the particles.
//!
//! **Invariant:** solvers know nothing of the service: no tokio, tonic,
//! axum, MCAP or job storage. They report failure as data ([`Failure`]),
//! never by panicking.
pub mod advection;
pub mod driver;
pub mod levelset;
pub mod sph;
pub mod vortex;

use std::fmt;

use crate::scene::{Scene, SceneError};

/// One output frame: particle positions and the requested fields, as
/// structures of arrays.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Simulated time.
    pub t: f64,
    /// Spatial dimension (1, 2 or 3); `positions` has this many arrays.
    pub dim: usize,
    /// `x`, then `y`, then `z` coordinates, as far as `dim` goes.
    pub positions: Vec<Vec<f64>>,
    /// Requested fields in request order: name and one value per particle.
    pub fields: Vec<(String, Vec<f64>)>,
    /// Requested mesh fields (written as `/grid/<name>`).
    pub grids: Vec<GridField>,
}

/// A scalar field on a regular 2D mesh, for the `/grid/<name>` channels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GridField {
    /// Field name (the channel is `/grid/<name>`).
    pub name: String,
    /// Position of the centre of cell (0, 0).
    pub origin: [f64; 2],
    /// Cell size along x and y.
    pub spacing: [f64; 2],
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Values, x fastest (`values[j * nx + i]`).
    pub values: Vec<f64>,
}

impl Frame {
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.positions.first().map_or(0, Vec::len)
    }

    /// True when the frame has no particles.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A field by name.
    pub fn field(&self, name: &str) -> Option<&[f64]> {
        self.fields
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }
}

/// A diagnostic value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A measured quantity.
    Number(f64),
    /// A count.
    Count(u64),
    /// A label, e.g. which time-step limit was binding.
    Text(String),
}

/// Named diagnostics of one state, in a stable order (the `/diagnostics`
/// channel writes them as JSON).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Diagnostics(pub Vec<(String, Value)>);

impl Diagnostics {
    /// Adds a number.
    pub fn num(&mut self, name: &str, x: f64) -> &mut Self {
        self.0.push((name.to_string(), Value::Number(x)));
        self
    }

    /// Adds a count.
    pub fn count(&mut self, name: &str, n: u64) -> &mut Self {
        self.0.push((name.to_string(), Value::Count(n)));
        self
    }

    /// Adds a label.
    pub fn text(&mut self, name: &str, s: impl Into<String>) -> &mut Self {
        self.0.push((name.to_string(), Value::Text(s.into())));
        self
    }

    /// A number by name.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0
            .iter()
            .find(|(n, _)| n == name)
            .and_then(|(_, v)| match v {
                Value::Number(x) => Some(*x),
                Value::Count(c) => Some(*c as f64),
                Value::Text(_) => None,
            })
    }
}

/// The method is failing: which check fired, and the numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    /// Short name of the check (`non_finite`, `lcfl`, `invariant_drift`, ...).
    pub check: &'static str,
    /// What was seen against what is allowed.
    pub detail: String,
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.check, self.detail)
    }
}

/// Estimated size of a configured run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Particles at t = 0.
    pub particles: usize,
    /// Bytes of particle state at t = 0 (the solver's own arrays).
    pub state_bytes: u64,
}

/// What a run will cost, estimated before anything is allocated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cost {
    /// Particles at t = 0.
    pub particles: usize,
    /// Steps to the end time (`None` when the step is only known once built).
    pub steps: Option<u64>,
    /// Wall-clock seconds on this machine's threads (`None` with `steps`).
    pub wall_s: Option<f64>,
    /// Peak bytes: the solver's state plus one frame being written.
    pub memory_bytes: u64,
}

/// Estimates the cost of running `configured` for `scene`: the step count
/// from the fixed or initial stable step, the time from the method's
/// measured cost per particle-step, the memory from its state and a frame.
pub fn cost(scene: &Scene, configured: &dyn Configured) -> Cost {
    let e = configured.estimate();
    let frames = scene.frame_times().len() as u64;
    let end = scene.time.end;
    let steps = match scene.time.dt.or_else(|| configured.initial_dt()) {
        _ if end == 0.0 => Some(0),
        Some(dt) if dt > 0.0 => Some((end / dt).ceil() as u64 + frames),
        _ => None,
    };
    let threads = rayon::current_num_threads().max(1) as f64;
    let wall_s = steps
        .map(|s| s as f64 * e.particles as f64 * configured.seconds_per_particle_step() / threads);
    let columns = 3 + configured.fields().len() as u64;
    // The frame's copy of every column, and its packed message.
    let frame_bytes = e.particles as u64 * columns * (8 + 8);
    Cost {
        particles: e.particles,
        steps,
        wall_s,
        memory_bytes: e.state_bytes + frame_bytes,
    }
}

/// A numerical method advancing a particle set in time.
pub trait Solver: Send {
    /// Current simulated time.
    fn time(&self) -> f64;
    /// Number of particles now.
    fn n_particles(&self) -> usize;
    /// The largest step the method allows in the current state (its CFL,
    /// diffusion or accuracy limit, including the scene's CFL number).
    fn stable_dt(&self) -> f64;
    /// Advances the state by `dt`.
    fn step(&mut self, dt: f64);
    /// Positions and the requested fields (names already validated).
    fn snapshot(&self, fields: &[String]) -> Frame;
    /// Invariants, errors and step information of the current state.
    fn diagnostics(&self) -> Diagnostics;
    /// `Err` when the method is failing (non-finite values, invariants
    /// drifting past their bounds, a CFL far beyond its limit).
    fn check(&self) -> Result<(), Failure>;
}

/// A validated solver configuration, ready to allocate.
pub trait Configured: Send {
    /// Fields the frames will carry, in order.
    fn fields(&self) -> &[String];
    /// Size of the run before it allocates.
    fn estimate(&self) -> Estimate;
    /// The stable step at t = 0 where it is known before building.
    fn initial_dt(&self) -> Option<f64> {
        None
    }
    /// Measured single-thread cost of one step per particle, in seconds
    /// (from `partiflow bench`); used for the wall-time estimate.
    fn seconds_per_particle_step(&self) -> f64 {
        1e-7
    }
    /// Allocates the initial state.
    fn build(self: Box<Self>) -> Box<dyn Solver>;
}

/// Validates the solver-specific part of `scene` (`[params]`, `[method]`,
/// `output.fields`) without allocating the particles.
pub fn configure(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    match scene.solver.as_str() {
        "advect2d" => advection::configure(scene),
        "vortex2d" => vortex::configure(scene),
        "sph1d" | "sph2d" | "sph3d" => sph::configure(scene),
        "levelset2d" | "levelset3d" => levelset::configure(scene),
        other => Err(SceneError::one(
            "solver",
            format!("unknown solver \"{other}\""),
        )),
    }
}

/// Checks `output.fields` against the fields a solver offers; `None`
/// selects `defaults`.
pub fn select_fields(
    requested: Option<&Vec<String>>,
    available: &[&str],
    defaults: &[&str],
    errors: &crate::scene::Errors,
) -> Vec<String> {
    let Some(requested) = requested else {
        return defaults.iter().map(|s| s.to_string()).collect();
    };
    let mut out: Vec<String> = Vec::new();
    for (i, f) in requested.iter().enumerate() {
        if ["x", "y", "z"].contains(&f.as_str()) {
            errors.push(
                format!("output.fields[{i}]"),
                format!("\"{f}\" is always written; list only the other fields"),
            );
        } else if !available.contains(&f.as_str()) {
            errors.push(
                format!("output.fields[{i}]"),
                format!(
                    "unknown field \"{f}\"; expected one of {}",
                    available.join(", ")
                ),
            );
        } else if out.contains(f) {
            errors.push(
                format!("output.fields[{i}]"),
                format!("\"{f}\" listed twice"),
            );
        } else {
            out.push(f.clone());
        }
    }
    out
}
