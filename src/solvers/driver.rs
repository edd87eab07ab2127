//! Runs a [`Solver`] from its initial state to the scene's end, landing
//! exactly on every frame time, checking the method's guards after every
//! step, and handing each frame to a [`FrameSink`].
//!
//! The driver is where every job's loop lives: the command line (`run`) and
//! the server's workers both call [`run`], so frames, guards, cancellation
//! and progress behave the same everywhere.
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use super::{Diagnostics, Failure, Frame, Solver};

/// Where frames go (an MCAP log, a test's vector).
pub trait FrameSink {
    /// Writes one frame with its diagnostics; called at every frame time.
    fn write_frame(&mut self, frame: &Frame, diagnostics: &Diagnostics) -> io::Result<()>;
}

impl FrameSink for Vec<(Frame, Diagnostics)> {
    fn write_frame(&mut self, frame: &Frame, diagnostics: &Diagnostics) -> io::Result<()> {
        self.push((frame.clone(), diagnostics.clone()));
        Ok(())
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Frame times, ascending, starting at 0 and ending at the end time.
    pub frame_times: Vec<f64>,
    /// A fixed step; `None` uses the solver's stable step.
    pub dt: Option<f64>,
    /// Fields of every frame.
    pub fields: Vec<String>,
}

impl Plan {
    /// The end time.
    pub fn end(&self) -> f64 {
        self.frame_times.last().copied().unwrap_or(0.0)
    }
}

/// Where a run stands, reported after every step and frame.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Simulated time reached.
    pub t: f64,
    /// End time.
    pub end: f64,
    /// Steps taken.
    pub steps: u64,
    /// Frames written.
    pub frames: u64,
    /// True right after a frame was written.
    pub frame_written: bool,
}

impl Progress {
    /// Fraction done, 0..1.
    pub fn fraction(&self) -> f64 {
        if self.end > 0.0 {
            (self.t / self.end).clamp(0.0, 1.0)
        } else {
            1.0
        }
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Reached the end time.
    Completed,
    /// Stopped on request; the frames written so far are complete.
    Cancelled,
    /// A guard fired; the last frame written shows the failing state.
    Failed {
        /// The check that fired.
        failure: Failure,
        /// Step at which it fired.
        step: u64,
        /// Simulated time at which it fired.
        t: f64,
    },
}

/// Summary of a run.
#[derive(Debug, Clone)]
pub struct Report {
    /// How it ended.
    pub outcome: Outcome,
    /// Steps taken.
    pub steps: u64,
    /// Frames written.
    pub frames: u64,
    /// Simulated time reached.
    pub t: f64,
    /// Wall-clock seconds.
    pub wall_s: f64,
}

/// Runs `f` on a thread of rayon's pool (directly when called from one).
/// A step called from outside the pool hands each of its parallel loops to
/// the pool and sleeps until the loop ends: a wake-up of the pool's
/// threads per loop, some forty per `dfsph` step. Inside the pool the
/// step's loops split across the pool's threads directly, and the caller
/// waits once per step. On the 3D dam break at 1e4 fluid particles (2
/// threads) that made `dfsph` 10-20 % faster.
fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| f())
}

/// Runs `solver` through `plan`, writing frames to `sink`. Stops early when
/// `cancel` is set or a guard fires; an error is returned only when the
/// sink fails.
pub fn run(
    solver: &mut dyn Solver,
    plan: &Plan,
    sink: &mut dyn FrameSink,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
) -> io::Result<Report> {
    let started = Instant::now();
    let end = plan.end();
    let mut steps = 0u64;
    let mut frames = 0u64;
    let mut last_dt = 0.0;
    let mut write = |solver: &dyn Solver, steps: u64, dt: f64, extra: Option<&Failure>| {
        let mut d = Diagnostics::default();
        d.num("t", solver.time())
            .count("step", steps)
            .num("dt", dt)
            .count("n_particles", solver.n_particles() as u64)
            .num("wall_s", started.elapsed().as_secs_f64());
        d.0.extend(solver.diagnostics().0);
        if let Some(f) = extra {
            d.text("failure", f.to_string());
        }
        sink.write_frame(&solver.snapshot(&plan.fields), &d)
    };
    let report = |outcome, steps, frames, t| Report {
        outcome,
        steps,
        frames,
        t,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let failed = |failure, steps, frames, t| {
        let outcome = Outcome::Failed {
            failure,
            step: steps,
            t,
        };
        report(outcome, steps, frames, t)
    };

    if let Err(failure) = solver.check() {
        write(solver, 0, 0.0, Some(&failure))?;
        let t = solver.time();
        return Ok(failed(failure, 0, 1, t));
    }
    write(solver, 0, 0.0, None)?;
    frames += 1;
    progress(&Progress {
        t: 0.0,
        end,
        steps,
        frames,
        frame_written: true,
    });

    for &target in plan.frame_times.iter().skip(1) {
        // Frame times are reached to round-off, not bit for bit.
        let tol = 1e-12 * target.abs().max(f64::MIN_POSITIVE);
        while target - solver.time() > tol {
            if cancel.load(Ordering::Relaxed) {
                return Ok(report(Outcome::Cancelled, steps, frames, solver.time()));
            }
            let t = solver.time();
            let stepped = on_pool(|| {
                let dt = plan.dt.unwrap_or_else(|| solver.stable_dt());
                if !(dt.is_finite() && dt > 0.0) {
                    return Err(dt);
                }
                // Land exactly on the frame time; avoid a sliver step right
                // before it.
                let remaining = target - t;
                let dt = if dt >= remaining * (1.0 - 1e-9) {
                    remaining
                } else if dt > 0.5 * remaining {
                    0.5 * remaining
                } else {
                    dt
                };
                solver.step(dt);
                Ok((dt, solver.check()))
            });
            let (dt, checked) = match stepped {
                Ok(s) => s,
                Err(dt) => {
                    let failure = Failure {
                        check: "time_step",
                        detail: format!("the stable time step is {dt} at t = {t}"),
                    };
                    write(solver, steps, last_dt, Some(&failure))?;
                    frames += 1;
                    return Ok(failed(failure, steps, frames, t));
                }
            };
            steps += 1;
            last_dt = dt;
            if let Err(failure) = checked {
                write(solver, steps, dt, Some(&failure))?;
                frames += 1;
                let t = solver.time();
                return Ok(failed(failure, steps, frames, t));
            }
            progress(&Progress {
                t: solver.time(),
                end,
                steps,
                frames,
                frame_written: false,
            });
            // Guard against a step too small to make progress in floating point.
            if solver.time() <= t {
                let failure = Failure {
                    check: "time_step",
                    detail: format!("step dt = {dt:e} made no progress at t = {t}"),
                };
                return Ok(failed(failure, steps, frames, t));
            }
        }
        write(solver, steps, last_dt, None)?;
        frames += 1;
        progress(&Progress {
            t: solver.time(),
            end,
            steps,
            frames,
            frame_written: true,
        });
    }
    Ok(report(Outcome::Completed, steps, frames, solver.time()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A clock: time advances by each step, at the stable step `dt`; it
    /// records each step's size and whether it ran on a thread of rayon's
    /// pool, and fails its check once past `fail_after`.
    struct Clock {
        t: f64,
        dt: f64,
        fail_after: f64,
        steps: Vec<(f64, bool)>,
    }

    impl Solver for Clock {
        fn time(&self) -> f64 {
            self.t
        }
        fn n_particles(&self) -> usize {
            1
        }
        fn stable_dt(&self) -> f64 {
            self.dt
        }
        fn step(&mut self, dt: f64) {
            self.steps
                .push((dt, rayon::current_thread_index().is_some()));
            self.t += dt;
        }
        fn snapshot(&self, _: &[String]) -> Frame {
            Frame {
                t: self.t,
                dim: 1,
                positions: vec![vec![self.t]],
                ..Frame::default()
            }
        }
        fn diagnostics(&self) -> Diagnostics {
            Diagnostics::default()
        }
        fn check(&self) -> Result<(), Failure> {
            if self.t > self.fail_after {
                return Err(Failure {
                    check: "clock",
                    detail: format!("t = {} past {}", self.t, self.fail_after),
                });
            }
            Ok(())
        }
    }

    fn run_clock(dt: f64, fail_after: f64) -> (Clock, Report, Vec<(Frame, Diagnostics)>) {
        let mut clock = Clock {
            t: 0.0,
            dt,
            fail_after,
            steps: Vec::new(),
        };
        let plan = Plan {
            frame_times: vec![0.0, 1.0, 2.0],
            dt: None,
            fields: Vec::new(),
        };
        let mut frames = Vec::new();
        let report = run(
            &mut clock,
            &plan,
            &mut frames,
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        (clock, report, frames)
    }

    #[test]
    fn steps_run_on_the_pool_and_land_on_the_frame_times() {
        // Called from a thread outside the pool (the test's own).
        assert!(rayon::current_thread_index().is_none());
        let (clock, report, frames) = run_clock(0.3, f64::INFINITY);
        assert!(matches!(report.outcome, Outcome::Completed));
        assert!(clock.steps.iter().all(|&(_, on_pool)| on_pool));
        // 0.3, 0.3, then 0.2 and 0.2 rather than 0.3 and a sliver of 0.1.
        let dts: Vec<f64> = clock.steps.iter().map(|s| s.0).collect();
        let per_frame = [0.3, 0.3, 0.2, 0.2];
        assert_eq!(dts.len(), 8, "{dts:?}");
        for (dt, want) in dts.iter().zip(per_frame.iter().cycle()) {
            assert!((dt - want).abs() < 1e-12, "{dts:?}");
        }
        let times: Vec<f64> = frames.iter().map(|(f, _)| f.t).collect();
        assert_eq!(times.len(), 3);
        for (t, want) in times.iter().zip([0.0, 1.0, 2.0]) {
            assert!((t - want).abs() < 1e-12, "{times:?}");
        }
    }

    #[test]
    fn a_failing_check_or_step_inside_the_pool_ends_the_run_as_failed() {
        let (clock, report, frames) = run_clock(0.3, 0.5);
        match report.outcome {
            Outcome::Failed { failure, step, t } => {
                assert_eq!(failure.check, "clock");
                assert_eq!(step, 2);
                assert!((t - 0.6).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(clock.steps.len(), 2);
        // The first frame and the failing state.
        assert_eq!(frames.len(), 2);
        assert!(frames[1].1 .0.iter().any(|(k, _)| k == "failure"));
        let (clock, report, _) = run_clock(f64::NAN, f64::INFINITY);
        match report.outcome {
            Outcome::Failed { failure, step, .. } => {
                assert_eq!((failure.check, step), ("time_step", 0));
            }
            other => panic!("{other:?}"),
        }
        assert!(clock.steps.is_empty());
    }
}
