//! Time integrators for particle trajectories `dx/dt = f(x, t)`.
//!
//! All three are written in Williamson's 2N-storage form (Williamson 1980;
//! Algorithm 1 of the course notes): per stage `j`,
//!
//! ```text
//! q <- a_j q + dt f(x, t + c_j dt)
//! x <- x + b_j q
//! ```
//!
//! so a step needs one extra array per state component (`q`) besides the
//! right-hand side, whatever the order. The third-order scheme has
//! `a = (0, -5/9, -153/128)`, `b = (1/3, 15/16, 8/15)`.

use rayon::prelude::*;

/// Which scheme advances the particles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Integrator {
    /// Forward Euler, first order (for stability studies).
    Euler,
    /// Explicit midpoint, second order.
    Rk2,
    /// Williamson's low-storage third-order Runge-Kutta.
    Rk3,
}

/// One stage of a 2N-storage Runge-Kutta scheme.
#[derive(Debug, Clone, Copy)]
pub struct Stage {
    /// Weight of the previous stage's `q`.
    pub a: f64,
    /// Weight of `q` in the state update.
    pub b: f64,
    /// Stage time as a fraction of `dt`.
    pub c: f64,
}

const EULER: [Stage; 1] = [Stage {
    a: 0.0,
    b: 1.0,
    c: 0.0,
}];
const MIDPOINT: [Stage; 2] = [
    Stage {
        a: 0.0,
        b: 0.5,
        c: 0.0,
    },
    Stage {
        a: -0.5,
        b: 1.0,
        c: 0.5,
    },
];
const WILLIAMSON3: [Stage; 3] = [
    Stage {
        a: 0.0,
        b: 1.0 / 3.0,
        c: 0.0,
    },
    Stage {
        a: -5.0 / 9.0,
        b: 15.0 / 16.0,
        c: 1.0 / 3.0,
    },
    Stage {
        a: -153.0 / 128.0,
        b: 8.0 / 15.0,
        c: 3.0 / 4.0,
    },
];

impl Integrator {
    /// The scheme's stages.
    pub fn stages(self) -> &'static [Stage] {
        match self {
            Integrator::Euler => &EULER,
            Integrator::Rk2 => &MIDPOINT,
            Integrator::Rk3 => &WILLIAMSON3,
        }
    }

    /// Formal order of accuracy.
    pub fn order(self) -> u32 {
        self.stages().len() as u32
    }

    /// Name as written in scenes.
    pub fn name(self) -> &'static str {
        match self {
            Integrator::Euler => "euler",
            Integrator::Rk2 => "rk2",
            Integrator::Rk3 => "rk3",
        }
    }
}

/// Steps a state of `D` components (e.g. `[x, y]` particle coordinates),
/// owning the scratch arrays so that a step allocates nothing once sized.
#[derive(Debug)]
pub struct LowStorageRk<const D: usize> {
    integrator: Integrator,
    q: [Vec<f64>; D],
    f: [Vec<f64>; D],
}

impl<const D: usize> LowStorageRk<D> {
    /// A stepper for `integrator`.
    pub fn new(integrator: Integrator) -> Self {
        LowStorageRk {
            integrator,
            q: std::array::from_fn(|_| Vec::new()),
            f: std::array::from_fn(|_| Vec::new()),
        }
    }

    /// The scheme in use.
    pub fn integrator(&self) -> Integrator {
        self.integrator
    }

    /// Advances `state` from `t` to `t + dt`. `rhs(t, state, out)` writes
    /// `f(state, t)` into `out` (every entry). Cost: one `rhs` call per
    /// stage plus 3 flops per entry per stage.
    pub fn step<F>(&mut self, t: f64, dt: f64, state: &mut [Vec<f64>; D], mut rhs: F)
    where
        F: FnMut(f64, &[Vec<f64>; D], &mut [Vec<f64>; D]),
    {
        let n = state[0].len();
        for ((x, q), f) in state.iter().zip(&mut self.q).zip(&mut self.f) {
            debug_assert_eq!(x.len(), n);
            q.resize(n, 0.0);
            f.resize(n, 0.0);
        }
        for stage in self.integrator.stages() {
            rhs(t + stage.c * dt, state, &mut self.f);
            let (a, b) = (stage.a, stage.b);
            for ((x, q), f) in state.iter_mut().zip(&mut self.q).zip(&self.f) {
                x.par_iter_mut()
                    .zip(q.par_iter_mut())
                    .zip(f.par_iter())
                    .for_each(|((x, q), f)| {
                        *q = a * *q + dt * f;
                        *x += b * *q;
                    });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Error at t = 1 of dx/dt = x cos t (exact x = exp(sin t)), for n steps.
    fn error(integrator: Integrator, n: usize) -> f64 {
        let mut rk = LowStorageRk::<1>::new(integrator);
        let mut state = [vec![1.0]];
        let dt = 1.0 / n as f64;
        for k in 0..n {
            rk.step(k as f64 * dt, dt, &mut state, |t, s, out| {
                out[0][0] = s[0][0] * t.cos();
            });
        }
        (state[0][0] - 1f64.sin().exp()).abs()
    }

    #[test]
    fn each_scheme_converges_at_its_order() {
        for integrator in [Integrator::Euler, Integrator::Rk2, Integrator::Rk3] {
            let (e1, e2) = (error(integrator, 40), error(integrator, 80));
            let order = (e1 / e2).log2();
            let p = integrator.order() as f64;
            assert!(
                (order - p).abs() < 0.15,
                "{}: measured order {order:.3}, expected {p}",
                integrator.name()
            );
        }
    }

    #[test]
    fn stage_times_are_consistent() {
        // c_j must equal the sum of b-weighted contributions reaching stage j:
        // integrating dx/dt = 1 exactly checks sum(b q) = dt and stage times.
        for integrator in [Integrator::Euler, Integrator::Rk2, Integrator::Rk3] {
            let mut rk = LowStorageRk::<1>::new(integrator);
            let mut state = [vec![0.0]];
            let mut seen = Vec::new();
            rk.step(0.0, 1.0, &mut state, |t, s, out| {
                seen.push((t, s[0][0]));
                out[0][0] = 1.0;
            });
            assert!((state[0][0] - 1.0).abs() < 1e-15);
            for (t, x) in seen {
                assert!(
                    (t - x).abs() < 1e-15,
                    "{}: stage at t={t} saw x={x}",
                    integrator.name()
                );
            }
        }
    }
}
