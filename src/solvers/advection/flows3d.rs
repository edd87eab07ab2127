//! Prescribed, divergence-free 3D velocity fields for passive transport
//! tests.
use std::f64::consts::PI;

/// A velocity field `u(x, t) = f(t) U(x)` in 3D (as [`super::flows::Flow2d`]).
pub trait Flow3d: Send + Sync {
    /// Time factor `f(t)`, with `|f| <= 1`.
    fn factor(&self, t: f64) -> f64;
    /// Spatial pattern `U(x)`.
    fn pattern(&self, p: [f64; 3]) -> [f64; 3];
    /// Frobenius norm of the pattern gradient (an upper bound of its
    /// largest singular value), for the Lagrangian CFL step.
    fn pattern_gradient_norm(&self, p: [f64; 3]) -> f64;
    /// The velocity at `p`, `t`.
    fn velocity(&self, p: [f64; 3], t: f64) -> [f64; 3] {
        let f = self.factor(t);
        self.pattern(p).map(|u| f * u)
    }
    /// True when every particle is back at its start at `t`.
    fn returns_at(&self, t: f64) -> bool;
}

/// The Enright et al. (2002) 3D deformation test on the unit cube,
/// `u = 2 sin^2(pi x) sin(2 pi y) sin(2 pi z) cos(pi t / T)`,
/// `v = -sin(2 pi x) sin^2(pi y) sin(2 pi z) cos(pi t / T)`,
/// `w = -sin(2 pi x) sin(2 pi y) sin^2(pi z) cos(pi t / T)`;
/// it reverses at `t = T/2`, so every particle is back at `t = T`.
#[derive(Debug, Clone)]
pub struct EnrightDeformation {
    /// The period `T` (3 in the standard test).
    pub period: f64,
}

impl Flow3d for EnrightDeformation {
    fn factor(&self, t: f64) -> f64 {
        (PI * t / self.period).cos()
    }
    fn pattern(&self, p: [f64; 3]) -> [f64; 3] {
        let [sx, sy, sz] = p.map(|x| (PI * x).sin());
        let [s2x, s2y, s2z] = p.map(|x| (2.0 * PI * x).sin());
        [
            2.0 * sx * sx * s2y * s2z,
            -s2x * sy * sy * s2z,
            -s2x * s2y * sz * sz,
        ]
    }
    fn pattern_gradient_norm(&self, p: [f64; 3]) -> f64 {
        let [sx, sy, sz] = p.map(|x| (PI * x).sin());
        let [s2x, s2y, s2z] = p.map(|x| (2.0 * PI * x).sin());
        let [c2x, c2y, c2z] = p.map(|x| (2.0 * PI * x).cos());
        // d/dx sin^2(pi x) = pi sin(2 pi x), d/dx sin(2 pi x) = 2 pi cos(2 pi x)
        let g = [
            2.0 * PI * s2x * s2y * s2z,
            4.0 * PI * sx * sx * c2y * s2z,
            4.0 * PI * sx * sx * s2y * c2z,
            -2.0 * PI * c2x * sy * sy * s2z,
            -PI * s2x * s2y * s2z,
            -2.0 * PI * s2x * sy * sy * c2z,
            -2.0 * PI * c2x * s2y * sz * sz,
            -2.0 * PI * s2x * c2y * sz * sz,
            -PI * s2x * s2y * s2z,
        ];
        g.iter().map(|x| x * x).sum::<f64>().sqrt()
    }
    fn returns_at(&self, t: f64) -> bool {
        let k = (t / self.period).round();
        (t - k * self.period).abs() <= 1e-9 * self.period
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enright_flow_is_solenoidal() {
        let f = EnrightDeformation { period: 3.0 };
        let e = 1e-6;
        for p in [[0.3, 0.7, 0.2], [0.81, 0.12, 0.55]] {
            let mut div = 0.0;
            for a in 0..3 {
                let (mut q, mut r) = (p, p);
                q[a] += e;
                r[a] -= e;
                div += (f.pattern(q)[a] - f.pattern(r)[a]) / (2.0 * e);
            }
            assert!(div.abs() < 1e-8, "divergence {div:e}");
            assert!(f.pattern_gradient_norm(p) > 0.0);
        }
    }
}
