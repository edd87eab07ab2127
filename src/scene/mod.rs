//! The scene format: what to simulate, at which resolution, for how long,
//! and what to write.
//!
//! A scene is TOML (a file, or the same text over gRPC):
//!
//! ```toml
//! name = "single vortex"
//! solver = "advect2d"          # the method family
//! preset = "single_vortex"     # the initial and boundary conditions
//! [params]                     # preset parameters, each with a default
//! period = 8.0
//! [resolution]
//! h = 0.01                     # particle spacing
//! [time]
//! end = 8.0                    # >= 0; 0 writes the initial frame only
//! lcfl = 0.05                  # or dt = ..., else the solver's own stable step
//! integrator = "rk3"           # rk3 (default) | rk2 | euler
//! [output]
//! every = 1.0                  # frame interval in simulated time
//! fields = ["id", "c", "u", "v"]
//! precision = "f32"            # f32 (default) | f64
//! [method]                     # solver knobs
//! ```
//!
//! [`Scene::parse`] checks the shape and the generic sections; the solver
//! then reads `[params]` and `[method]` (see `solvers::configure`). Unknown
//! keys anywhere are errors naming their key path.
mod error;
mod reader;

pub use error::{Errors, FieldError, SceneError};
pub use reader::{type_name, Bound, TableReader};

use toml::Table;

use crate::core::integrators::Integrator;

/// The solvers a scene may name.
pub const SOLVERS: &[&str] = &[
    "advect2d",
    "vortex2d",
    "sph1d",
    "sph2d",
    "sph3d",
    "levelset2d",
    "levelset3d",
];

/// Number type of the particle fields written to the MCAP file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// 4-byte floats (the default: half the size, ~7 digits).
    F32,
    /// 8-byte floats, for analysis at full precision.
    F64,
}

/// Chunk compression of the MCAP file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// No compression.
    None,
    /// LZ4: fastest.
    Lz4,
    /// Zstandard: smaller files (the default).
    Zstd,
}

/// `[time]`: how long, and how to step.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeSpec {
    /// End of the simulation in simulated time units (>= 0).
    pub end: f64,
    /// A fixed time step; `None` lets the solver choose its stable step.
    pub dt: Option<f64>,
    /// A Lagrangian CFL number `dt * max|grad u|` the solver's step must keep.
    pub lcfl: Option<f64>,
    /// Time integrator (default Williamson's low-storage RK3).
    pub integrator: Integrator,
}

/// `[output]`: what each frame holds, and how often one is written.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputSpec {
    /// Frame interval; `None` writes frames at t = 0 and at `end` only.
    pub every: Option<f64>,
    /// Requested particle fields; `None` means the solver's default set.
    pub fields: Option<Vec<String>>,
    /// Number type of the particle fields.
    pub precision: Precision,
    /// MCAP chunk compression.
    pub compression: Compression,
}

/// A parsed scene whose generic sections are valid. `params` and `method`
/// are validated by the solver the scene names.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Human-readable name.
    pub name: String,
    /// The solver family (one of [`SOLVERS`]).
    pub solver: String,
    /// The preset of that solver.
    pub preset: String,
    /// `[params]`, read by the solver.
    pub params: Table,
    /// `resolution.h`, the particle spacing, when given.
    pub h: Option<f64>,
    /// `[time]`.
    pub time: TimeSpec,
    /// `[output]`.
    pub output: OutputSpec,
    /// `[method]`, read by the solver.
    pub method: Table,
    /// The scene's text, as submitted (stored with its results).
    pub source: String,
}

impl Scene {
    /// Parses and checks the generic part of a scene; reports every problem
    /// found, each under its key path.
    pub fn parse(text: &str) -> Result<Scene, SceneError> {
        let root: Table = text.parse().map_err(|e: toml::de::Error| {
            let msg = e.message().to_string();
            let at = e
                .span()
                .map(|s| {
                    let line = text[..s.start].matches('\n').count() + 1;
                    format!(" (line {line})")
                })
                .unwrap_or_default();
            SceneError::one("", format!("invalid TOML{at}: {msg}"))
        })?;
        let errors = Errors::default();
        let top = TableReader::new("", &root, &errors);

        let name = top.opt_string("name").unwrap_or_default();
        if !top.has("name") {
            top.error("name", "missing; expected a string");
        }
        let _ = top.opt_string("description");
        let solver = match top.opt_string("solver") {
            Some(s) if SOLVERS.contains(&s.as_str()) => s,
            Some(s) => {
                top.error(
                    "solver",
                    format!(
                        "unknown solver \"{s}\"; expected one of {}",
                        SOLVERS.join(", ")
                    ),
                );
                String::new()
            }
            None => {
                if !top.has("solver") {
                    top.error(
                        "solver",
                        format!("missing; expected one of {}", SOLVERS.join(", ")),
                    );
                }
                String::new()
            }
        };
        let preset = top.opt_string("preset").unwrap_or_default();
        if !top.has("preset") {
            top.error(
                "preset",
                "missing; expected the name of a preset of the solver",
            );
        }

        let empty = Table::new();
        let section = |key: &str| top.table(key);
        let params = match root.get("params") {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => Table::new(),
        };
        let method = match root.get("method") {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => Table::new(),
        };
        // `[params]` and `[method]` are read by the solver; only their type is checked here.
        drop(section("params"));
        drop(section("method"));

        let res = section("resolution")
            .unwrap_or_else(|| TableReader::new("resolution", &empty, &errors));
        let h = res.opt_f64("h", Bound::Positive);
        res.finish();

        let time = section("time");
        if time.is_none() && !root.contains_key("time") {
            errors.push("time", "missing; expected a table with at least `end`");
        }
        let time = time.unwrap_or_else(|| TableReader::new("time", &empty, &errors));
        let end = if root.contains_key("time") {
            time.required_f64("end", Bound::NonNegative).unwrap_or(0.0)
        } else {
            0.0
        };
        let dt = time.opt_f64("dt", Bound::Positive);
        let lcfl = time.opt_f64("lcfl", Bound::Positive);
        if dt.is_some() && lcfl.is_some() {
            time.error(
                "lcfl",
                "conflicts with time.dt; give a fixed dt or a CFL number, not both",
            );
        }
        let integrator = match time
            .choice("integrator", "rk3", &["rk3", "rk2", "euler"])
            .as_str()
        {
            "rk2" => Integrator::Rk2,
            "euler" => Integrator::Euler,
            _ => Integrator::Rk3,
        };
        time.finish();

        let out = section("output").unwrap_or_else(|| TableReader::new("output", &empty, &errors));
        let every = out.opt_f64("every", Bound::Positive);
        let fields = out.strings("fields");
        let precision = match out.choice("precision", "f32", &["f32", "f64"]).as_str() {
            "f64" => Precision::F64,
            _ => Precision::F32,
        };
        let compression = match out
            .choice("compression", "zstd", &["zstd", "lz4", "none"])
            .as_str()
        {
            "lz4" => Compression::Lz4,
            "none" => Compression::None,
            _ => Compression::Zstd,
        };
        out.finish();
        top.finish();

        errors.into_result(Scene {
            name,
            solver,
            preset,
            params,
            h,
            time: TimeSpec {
                end,
                dt,
                lcfl,
                integrator,
            },
            output: OutputSpec {
                every,
                fields,
                precision,
                compression,
            },
            method,
            source: text.to_string(),
        })
    }

    /// Simulated times at which frames are written: 0, every `every`, and
    /// `end` (once, also when `end` is a multiple of `every`).
    pub fn frame_times(&self) -> Vec<f64> {
        frame_times(self.time.end, self.output.every)
    }
}

/// Frame times for a run to `end` with frames every `every`.
pub fn frame_times(end: f64, every: Option<f64>) -> Vec<f64> {
    let mut times = vec![0.0];
    if end <= 0.0 {
        return times;
    }
    if let Some(every) = every {
        // Relative tolerance so that `end` = k * every does not give a sliver frame.
        let tol = 1e-9 * every;
        let mut k = 1u64;
        loop {
            let t = k as f64 * every;
            if t >= end - tol {
                break;
            }
            times.push(t);
            k += 1;
        }
    }
    times.push(end);
    times
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "sv"
solver = "advect2d"
preset = "single_vortex"
[params]
period = 8.0
[resolution]
h = 0.02
[time]
end = 8.0
[output]
every = 1.0
fields = ["id", "c"]
"#;

    #[test]
    fn parses_a_valid_scene() {
        let s = Scene::parse(GOOD).unwrap();
        assert_eq!(s.solver, "advect2d");
        assert_eq!(s.h, Some(0.02));
        assert_eq!(s.time.end, 8.0);
        assert_eq!(s.time.integrator, Integrator::Rk3);
        assert_eq!(s.output.precision, Precision::F32);
        assert_eq!(s.frame_times().len(), 9);
    }

    fn errors_of(text: &str) -> SceneError {
        Scene::parse(text).expect_err("scene should be rejected")
    }

    #[test]
    fn unknown_keys_name_their_path() {
        let e = errors_of(&GOOD.replace("[output]", "[output]\nbogus_key = 1"));
        assert!(
            e.to_string().contains("output.bogus_key: unknown key"),
            "{e}"
        );
        let e = errors_of(&format!("colour = \"red\"\n{GOOD}"));
        assert!(e.names("colour"), "{e}");
        let e = errors_of(&format!("{GOOD}\n[extra]\nx = 1"));
        assert!(e.names("extra"), "{e}");
    }

    #[test]
    fn bad_values_name_their_path_and_expectation() {
        let e = errors_of(&GOOD.replace("end = 8.0", "end = -1"));
        assert!(
            e.to_string().contains("time.end: must be >= 0, got -1"),
            "{e}"
        );
        let e = errors_of(&GOOD.replace("end = 8.0", "end = 8.0\ndt = 0"));
        assert!(e.to_string().contains("time.dt: must be > 0, got 0"), "{e}");
        let e = errors_of(&GOOD.replace("h = 0.02", "h = -0.5"));
        assert!(e.names("resolution.h"), "{e}");
        let e = errors_of(&GOOD.replace("every = 1.0", "every = 0.0"));
        assert!(e.names("output.every"), "{e}");
        let e = errors_of(&GOOD.replace("end = 8.0", "end = \"soon\""));
        assert!(
            e.to_string()
                .contains("time.end: expected a number, got a string"),
            "{e}"
        );
        let e = errors_of(&GOOD.replace("[\"id\", \"c\"]", "[\"id\", 3]"));
        assert!(e.names("output.fields[1]"), "{e}");
        let e = errors_of(&GOOD.replace("advect2d", "nbody"));
        assert!(
            e.to_string().contains("solver: unknown solver \"nbody\""),
            "{e}"
        );
        let e = errors_of(&GOOD.replace("end = 8.0", "end = 8.0\nintegrator = \"rk9\""));
        assert!(e.names("time.integrator"), "{e}");
    }

    #[test]
    fn reports_every_problem_at_once() {
        let bad = GOOD
            .replace("end = 8.0", "end = -1")
            .replace("h = 0.02", "h = 0");
        let e = errors_of(&bad);
        assert_eq!(e.errors.len(), 2, "{e}");
    }

    #[test]
    fn syntax_errors_give_the_line() {
        let e = errors_of("name = \"x\"\nsolver = ");
        assert!(e.to_string().starts_with("invalid TOML (line 2)"), "{e}");
    }

    #[test]
    fn missing_sections_are_named() {
        let e = errors_of("name = \"x\"\nsolver = \"advect2d\"\npreset = \"p\"");
        assert!(e.names("time"), "{e}");
        let e = errors_of("solver = \"advect2d\"\npreset = \"p\"\n[time]\nend = 1");
        assert!(e.names("name"), "{e}");
    }

    #[test]
    fn frame_times_follow_the_contract() {
        assert_eq!(frame_times(0.0, Some(1.0)), vec![0.0]);
        assert_eq!(frame_times(2.0, Some(1.0)), vec![0.0, 1.0, 2.0]);
        assert_eq!(frame_times(2.5, Some(1.0)), vec![0.0, 1.0, 2.0, 2.5]);
        assert_eq!(frame_times(3.0, None), vec![0.0, 3.0]);
        // 0.1 * 3 is not exactly 0.3: no sliver frame next to the end.
        assert_eq!(frame_times(0.3, Some(0.1)).len(), 4);
    }
}
