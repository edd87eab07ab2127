//! Vorticity fields used as initial conditions (and exact solutions) for the
//! 2D vortex solver, as plain functions of position. Sample them on the
//! lattice with [`super::vic::VortexSolver2::from_vorticity`].

use crate::core::rng::SplitMix64;
use std::f64::consts::PI;

/// Lamb-Oseen vortex centred at the origin,
/// `omega = Gamma / (4 pi nu t) exp(-r^2 / (4 nu t))` with `t = t_eff`
/// (physical time plus the virtual origin `t0`). Exact solution of the
/// Navier-Stokes equations; for `nu = 0` read `4 nu t_eff` as the squared
/// core radius (steady Euler solution).
pub fn lamb_oseen_omega(x: f64, y: f64, circulation: f64, four_nu_t: f64) -> f64 {
    let r2 = x * x + y * y;
    circulation / (PI * four_nu_t) * (-r2 / four_nu_t).exp()
}

/// Velocity of the Lamb-Oseen vortex,
/// `u_theta = Gamma / (2 pi r) (1 - exp(-r^2 / (4 nu t)))`.
pub fn lamb_oseen_velocity(x: f64, y: f64, circulation: f64, four_nu_t: f64) -> (f64, f64) {
    let r2 = x * x + y * y;
    if r2 == 0.0 {
        return (0.0, 0.0);
    }
    let k = circulation / (2.0 * PI * r2) * -(-r2 / four_nu_t).exp_m1();
    (-y * k, x * k)
}

/// Taylor-Green vortex on the periodic box `[0, 2 pi]^2`:
/// `omega = 2 sin x sin y exp(-2 nu t)` (stream function `sin x sin y`),
/// an exact Navier-Stokes solution whose advection term vanishes.
pub fn taylor_green_omega(x: f64, y: f64, nu: f64, t: f64) -> f64 {
    2.0 * x.sin() * y.sin() * (-2.0 * nu * t).exp()
}

/// Taylor-Green velocity `(sin x cos y, -cos x sin y) exp(-2 nu t)`.
pub fn taylor_green_velocity(x: f64, y: f64, nu: f64, t: f64) -> (f64, f64) {
    let d = (-2.0 * nu * t).exp();
    (x.sin() * y.cos() * d, -x.cos() * y.sin() * d)
}

/// Elliptical vortex patch with a smooth, compactly supported profile:
/// `omega = omega0 (1 - rho^2)^power` for `rho < 1`, 0 outside, with
/// `rho^2 = (x'/a)^2 + (y'/b)^2` in axes rotated by `angle`. `power >= 3`
/// keeps the profile C^2 so that second-order methods converge at order 2.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EllipticalPatch {
    /// Peak vorticity (at the centre).
    pub omega0: f64,
    /// Semi-axis along the rotated x' axis.
    pub a: f64,
    /// Semi-axis along the rotated y' axis.
    pub b: f64,
    /// Rotation of the axes (radians, counter-clockwise).
    pub angle: f64,
    /// Exponent of the profile `(1 - rho^2)^power`.
    pub power: i32,
}

impl EllipticalPatch {
    /// Vorticity at `(x, y)`.
    pub fn omega(&self, x: f64, y: f64) -> f64 {
        let (s, c) = self.angle.sin_cos();
        let xr = c * x + s * y;
        let yr = -s * x + c * y;
        let rho2 = (xr / self.a).powi(2) + (yr / self.b).powi(2);
        if rho2 < 1.0 {
            self.omega0 * (1.0 - rho2).powi(self.power)
        } else {
            0.0
        }
    }

    /// Total circulation `omega0 pi a b / (power + 1)`.
    pub fn circulation(&self) -> f64 {
        self.omega0 * PI * self.a * self.b / (self.power as f64 + 1.0)
    }
}

/// A Gaussian vortex blob `Gamma / (2 pi s^2) exp(-|x - c|^2 / (2 s^2))`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GaussianBlob {
    /// Centre, x.
    pub x: f64,
    /// Centre, y.
    pub y: f64,
    /// Total circulation of the blob.
    pub circulation: f64,
    /// Gaussian core width (standard deviation).
    pub sigma: f64,
}

impl GaussianBlob {
    /// Vorticity at `(x, y)`.
    pub fn omega(&self, x: f64, y: f64) -> f64 {
        let r2 = (x - self.x).powi(2) + (y - self.y).powi(2);
        let s2 = self.sigma * self.sigma;
        self.circulation / (2.0 * PI * s2) * (-r2 / (2.0 * s2)).exp()
    }
}

/// Vorticity of a sum of Gaussian blobs.
pub fn blobs_omega(blobs: &[GaussianBlob], x: f64, y: f64) -> f64 {
    blobs.iter().map(|b| b.omega(x, y)).sum()
}

/// Two co-rotating Gaussian vortices of equal circulation at `(+-d/2, 0)`:
/// the classical merger configuration (merger happens for `sigma/d` above
/// roughly 0.24).
pub fn corotating_pair(separation: f64, circulation_each: f64, sigma: f64) -> [GaussianBlob; 2] {
    let b = |x| GaussianBlob {
        x,
        y: 0.0,
        circulation: circulation_each,
        sigma,
    };
    [b(-0.5 * separation), b(0.5 * separation)]
}

/// `n` Gaussian blobs with seeded positions in `[xmin, xmax] x [ymin, ymax]`,
/// circulations uniform in `[-gamma_max, gamma_max]` and core sizes uniform
/// in `[sigma_min, sigma_max]` (SplitMix64: same seed, same blobs).
pub fn random_blobs(
    seed: u64,
    n: usize,
    bounds: [f64; 4],
    gamma_max: f64,
    sigma_range: [f64; 2],
) -> Vec<GaussianBlob> {
    let mut r = SplitMix64::new(seed);
    (0..n)
        .map(|_| GaussianBlob {
            x: r.uniform(bounds[0], bounds[1]),
            y: r.uniform(bounds[2], bounds[3]),
            circulation: r.uniform(-gamma_max, gamma_max),
            sigma: r.uniform(sigma_range[0], sigma_range[1]),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Check curl(u) = omega and div(u) = 0 by central differences.
    fn check_velocity(
        om: impl Fn(f64, f64) -> f64,
        vel: impl Fn(f64, f64) -> (f64, f64),
        pts: &[(f64, f64)],
    ) {
        let d = 1e-5;
        for &(x, y) in pts {
            let dvdx = (vel(x + d, y).1 - vel(x - d, y).1) / (2.0 * d);
            let dudy = (vel(x, y + d).0 - vel(x, y - d).0) / (2.0 * d);
            let dudx = (vel(x + d, y).0 - vel(x - d, y).0) / (2.0 * d);
            let dvdy = (vel(x, y + d).1 - vel(x, y - d).1) / (2.0 * d);
            assert!((dvdx - dudy - om(x, y)).abs() < 1e-7, "curl at ({x},{y})");
            assert!((dudx + dvdy).abs() < 1e-7, "div at ({x},{y})");
        }
    }

    #[test]
    fn exact_velocities_are_consistent_with_vorticity() {
        let pts = [(0.3, -0.2), (1.1, 0.7), (-0.5, 2.0)];
        check_velocity(
            |x, y| lamb_oseen_omega(x, y, 2.0, 0.8),
            |x, y| lamb_oseen_velocity(x, y, 2.0, 0.8),
            &pts,
        );
        check_velocity(
            |x, y| taylor_green_omega(x, y, 0.1, 0.5),
            |x, y| taylor_green_velocity(x, y, 0.1, 0.5),
            &pts,
        );
    }

    #[test]
    fn circulations_integrate_correctly() {
        let h = 0.01;
        let mut s_lo = 0.0;
        let mut s_pat = 0.0;
        let mut s_pair = 0.0;
        let patch = EllipticalPatch {
            omega0: 2.0,
            a: 1.0,
            b: 0.5,
            angle: 0.3,
            power: 4,
        };
        let pair = corotating_pair(1.0, 0.7, 0.2);
        for j in -400..=400 {
            for i in -400..=400 {
                let (x, y) = (i as f64 * h, j as f64 * h);
                s_lo += lamb_oseen_omega(x, y, 1.5, 0.5) * h * h;
                s_pat += patch.omega(x, y) * h * h;
                s_pair += blobs_omega(&pair, x, y) * h * h;
            }
        }
        assert!((s_lo - 1.5).abs() < 1e-10, "{s_lo}");
        assert!(
            (s_pat - patch.circulation()).abs() < 1e-4,
            "{s_pat} vs {}",
            patch.circulation()
        );
        assert!((s_pair - 1.4).abs() < 1e-10, "{s_pair}");
        let a = random_blobs(9, 5, [-1.0, 1.0, -1.0, 1.0], 1.0, [0.1, 0.2]);
        let b = random_blobs(9, 5, [-1.0, 1.0, -1.0, 1.0], 1.0, [0.1, 0.2]);
        assert_eq!(a, b);
        assert!(a
            .iter()
            .all(|q| q.sigma >= 0.1 && q.sigma < 0.2 && q.x.abs() <= 1.0));
    }
}
