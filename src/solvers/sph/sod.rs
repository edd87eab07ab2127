//! The exact solution of the Riemann problem of the 1D Euler equations for
//! an ideal gas (Toro, *Riemann Solvers and Numerical Methods for Fluid
//! Dynamics*, ch. 4): Newton iteration on the star pressure, then sampling
//! of the self-similar solution at `(x - x0) / t`.
//!
//! Cost: the star state is solved once (a few Newton steps); each sample is
//! O(1).

/// A primitive gas state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    /// Density.
    pub rho: f64,
    /// Velocity.
    pub u: f64,
    /// Pressure.
    pub p: f64,
}

/// A solved Riemann problem.
#[derive(Debug, Clone, Copy)]
pub struct Riemann {
    left: Primitive,
    right: Primitive,
    gamma: f64,
    p_star: f64,
    u_star: f64,
}

impl Riemann {
    /// Solves the problem with states `left`, `right` (densities and
    /// pressures > 0). `None` when the states generate a vacuum.
    pub fn new(left: Primitive, right: Primitive, gamma: f64) -> Option<Self> {
        let (cl, cr) = (
            (gamma * left.p / left.rho).sqrt(),
            (gamma * right.p / right.rho).sqrt(),
        );
        if 2.0 / (gamma - 1.0) * (cl + cr) <= right.u - left.u {
            return None;
        }
        let f = |p: f64, s: Primitive, c: f64| -> (f64, f64) {
            if p > s.p {
                let a = 2.0 / ((gamma + 1.0) * s.rho);
                let b = (gamma - 1.0) / (gamma + 1.0) * s.p;
                let q = (a / (p + b)).sqrt();
                ((p - s.p) * q, q * (1.0 - 0.5 * (p - s.p) / (b + p)))
            } else {
                let r = p / s.p;
                let e = (gamma - 1.0) / (2.0 * gamma);
                (
                    2.0 * c / (gamma - 1.0) * (r.powf(e) - 1.0),
                    1.0 / (s.rho * c) * r.powf(-(gamma + 1.0) / (2.0 * gamma)),
                )
            }
        };
        // Two-rarefaction guess, then Newton.
        let e = (gamma - 1.0) / (2.0 * gamma);
        let mut p = ((cl + cr - 0.5 * (gamma - 1.0) * (right.u - left.u))
            / (cl / left.p.powf(e) + cr / right.p.powf(e)))
        .powf(1.0 / e)
        .max(1e-10);
        for _ in 0..100 {
            let (fl, dl) = f(p, left, cl);
            let (fr, dr) = f(p, right, cr);
            let next = (p - (fl + fr + right.u - left.u) / (dl + dr)).max(1e-12);
            let done = (next - p).abs() / (0.5 * (next + p)) < 1e-14;
            p = next;
            if done {
                break;
            }
        }
        let (fl, _) = f(p, left, cl);
        let (fr, _) = f(p, right, cr);
        Some(Riemann {
            left,
            right,
            gamma,
            p_star: p,
            u_star: 0.5 * (left.u + right.u) + 0.5 * (fr - fl),
        })
    }

    /// Pressure and velocity of the star region.
    pub fn star(&self) -> (f64, f64) {
        (self.p_star, self.u_star)
    }

    /// The state at similarity coordinate `s = (x - x0) / t`.
    pub fn sample(&self, s: f64) -> Primitive {
        let g = self.gamma;
        let (ps, us) = (self.p_star, self.u_star);
        let gm = (g - 1.0) / (g + 1.0);
        if s <= us {
            let l = self.left;
            let cl = (g * l.p / l.rho).sqrt();
            if ps > l.p {
                let sl =
                    l.u - cl * ((g + 1.0) / (2.0 * g) * ps / l.p + (g - 1.0) / (2.0 * g)).sqrt();
                if s <= sl {
                    l
                } else {
                    let r = ps / l.p;
                    Primitive {
                        rho: l.rho * (r + gm) / (gm * r + 1.0),
                        u: us,
                        p: ps,
                    }
                }
            } else {
                let shl = l.u - cl;
                let csl = cl * (ps / l.p).powf((g - 1.0) / (2.0 * g));
                let stl = us - csl;
                if s <= shl {
                    l
                } else if s >= stl {
                    Primitive {
                        rho: l.rho * (ps / l.p).powf(1.0 / g),
                        u: us,
                        p: ps,
                    }
                } else {
                    let k = 2.0 / (g + 1.0) + gm / cl * (l.u - s);
                    Primitive {
                        rho: l.rho * k.powf(2.0 / (g - 1.0)),
                        u: 2.0 / (g + 1.0) * (cl + 0.5 * (g - 1.0) * l.u + s),
                        p: l.p * k.powf(2.0 * g / (g - 1.0)),
                    }
                }
            }
        } else {
            let r = self.right;
            let cr = (g * r.p / r.rho).sqrt();
            if ps > r.p {
                let sr =
                    r.u + cr * ((g + 1.0) / (2.0 * g) * ps / r.p + (g - 1.0) / (2.0 * g)).sqrt();
                if s >= sr {
                    r
                } else {
                    let q = ps / r.p;
                    Primitive {
                        rho: r.rho * (q + gm) / (gm * q + 1.0),
                        u: us,
                        p: ps,
                    }
                }
            } else {
                let shr = r.u + cr;
                let csr = cr * (ps / r.p).powf((g - 1.0) / (2.0 * g));
                let str_ = us + csr;
                if s >= shr {
                    r
                } else if s <= str_ {
                    Primitive {
                        rho: r.rho * (ps / r.p).powf(1.0 / g),
                        u: us,
                        p: ps,
                    }
                } else {
                    let k = 2.0 / (g + 1.0) - gm / cr * (r.u - s);
                    Primitive {
                        rho: r.rho * k.powf(2.0 / (g - 1.0)),
                        u: 2.0 / (g + 1.0) * (-cr + 0.5 * (g - 1.0) * r.u + s),
                        p: r.p * k.powf(2.0 * g / (g - 1.0)),
                    }
                }
            }
        }
    }

    /// Speeds of the leftmost and rightmost waves (head of a rarefaction or
    /// the shock): the solution differs from the initial states only
    /// between `x0 + s_min t` and `x0 + s_max t`.
    pub fn extent(&self) -> (f64, f64) {
        let g = self.gamma;
        let (l, r) = (self.left, self.right);
        let cl = (g * l.p / l.rho).sqrt();
        let cr = (g * r.p / r.rho).sqrt();
        let ps = self.p_star;
        let smin = if ps > l.p {
            l.u - cl * ((g + 1.0) / (2.0 * g) * ps / l.p + (g - 1.0) / (2.0 * g)).sqrt()
        } else {
            l.u - cl
        };
        let smax = if ps > r.p {
            r.u + cr * ((g + 1.0) / (2.0 * g) * ps / r.p + (g - 1.0) / (2.0 * g)).sqrt()
        } else {
            r.u + cr
        };
        (smin, smax)
    }

    /// The state at `x` and time `t > 0` for an interface at `x0`.
    pub fn at(&self, x: f64, x0: f64, t: f64) -> Primitive {
        if t <= 0.0 {
            return if x < x0 { self.left } else { self.right };
        }
        self.sample((x - x0) / t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sod_star_state_matches_toro() {
        // Toro, Table 4.2, test 1: p* = 0.30313, u* = 0.92745.
        let r = Riemann::new(
            Primitive {
                rho: 1.0,
                u: 0.0,
                p: 1.0,
            },
            Primitive {
                rho: 0.125,
                u: 0.0,
                p: 0.1,
            },
            1.4,
        )
        .unwrap();
        let (p, u) = r.star();
        assert!(
            (p - 0.30313).abs() < 1e-5 && (u - 0.92745).abs() < 1e-5,
            "p* {p}, u* {u}"
        );
        // Star densities left/right of the contact: 0.42632, 0.26557.
        let l = r.sample(u - 1e-9).rho;
        let rr = r.sample(u + 1e-9).rho;
        assert!(
            (l - 0.42632).abs() < 1e-5 && (rr - 0.26557).abs() < 1e-5,
            "{l} {rr}"
        );
        // Toro test 3 (strong): p* = 460.894, u* = 19.5975.
        let r = Riemann::new(
            Primitive {
                rho: 1.0,
                u: 0.0,
                p: 1000.0,
            },
            Primitive {
                rho: 1.0,
                u: 0.0,
                p: 0.01,
            },
            1.4,
        )
        .unwrap();
        let (p, u) = r.star();
        assert!(
            (p - 460.894).abs() < 1e-3 && (u - 19.5975).abs() < 1e-4,
            "p* {p}, u* {u}"
        );
    }
}
