//! Prescribed, divergence-free velocity fields for passive transport tests.
use std::f64::consts::PI;

/// A velocity field `u(x, y, t) = f(t) U(x, y)`: a spatial pattern with a
/// time factor, so that the largest velocity gradient over all times is the
/// spatial one (used for the Lagrangian CFL step).
pub trait Flow2d: Send + Sync {
    /// Time factor `f(t)`, with `|f| <= 1`.
    fn factor(&self, t: f64) -> f64;
    /// Spatial pattern `U(x, y)`.
    fn pattern(&self, x: f64, y: f64) -> (f64, f64);
    /// Gradient of the pattern `[du/dx, du/dy, dv/dx, dv/dy]`.
    fn pattern_gradient(&self, x: f64, y: f64) -> [f64; 4];
    /// The velocity at `(x, y, t)`.
    fn velocity(&self, x: f64, y: f64, t: f64) -> (f64, f64) {
        let f = self.factor(t);
        let (u, v) = self.pattern(x, y);
        (f * u, f * v)
    }
    /// Where the exact particle positions are known at `t`: maps a start
    /// position to the position at `t`.
    fn exact(&self, x0: f64, y0: f64, t: f64) -> Option<(f64, f64)>;
    /// A quantity every trajectory keeps (e.g. the distance to a rotation
    /// axis), for the drift guard.
    fn conserved(&self, _x: f64, _y: f64) -> Option<f64> {
        None
    }
    /// True when trajectories never leave the unit square.
    fn keeps_unit_square(&self) -> bool {
        false
    }
}

/// Largest singular value of a 2x2 matrix `[a, b; c, d]`: the norm used in
/// the Lagrangian CFL `dt |grad u| < C`.
pub fn norm2(g: [f64; 4]) -> f64 {
    let [a, b, c, d] = g;
    let s = a * a + b * b + c * c + d * d;
    let det = a * d - b * c;
    (0.5 * (s + (s * s - 4.0 * det * det).max(0.0).sqrt())).sqrt()
}

/// Rigid rotation about `axis` with angular velocity `2 pi / period`.
#[derive(Debug, Clone)]
pub struct SolidRotation {
    /// Centre of rotation.
    pub axis: [f64; 2],
    /// Time for one revolution.
    pub period: f64,
}

impl SolidRotation {
    fn omega(&self) -> f64 {
        2.0 * PI / self.period
    }
}

impl Flow2d for SolidRotation {
    fn factor(&self, _t: f64) -> f64 {
        1.0
    }
    fn pattern(&self, x: f64, y: f64) -> (f64, f64) {
        let w = self.omega();
        (-w * (y - self.axis[1]), w * (x - self.axis[0]))
    }
    fn pattern_gradient(&self, _x: f64, _y: f64) -> [f64; 4] {
        let w = self.omega();
        [0.0, -w, w, 0.0]
    }
    fn exact(&self, x0: f64, y0: f64, t: f64) -> Option<(f64, f64)> {
        let (s, c) = (self.omega() * t).sin_cos();
        let (dx, dy) = (x0 - self.axis[0], y0 - self.axis[1]);
        Some((
            self.axis[0] + c * dx - s * dy,
            self.axis[1] + s * dx + c * dy,
        ))
    }
    fn conserved(&self, x: f64, y: f64) -> Option<f64> {
        Some((x - self.axis[0]).hypot(y - self.axis[1]))
    }
}

/// LeVeque's single-vortex deformation flow on the unit square:
/// `u = -sin^2(pi x) sin(2 pi y) cos(pi t / T)`,
/// `v =  sin^2(pi y) sin(2 pi x) cos(pi t / T)`.
/// The flow reverses at `t = T/2`, so every particle is back at its start
/// at `t = T` (and at every multiple of `T`).
#[derive(Debug, Clone)]
pub struct SingleVortex {
    /// The period `T`.
    pub period: f64,
}

impl Flow2d for SingleVortex {
    fn factor(&self, t: f64) -> f64 {
        (PI * t / self.period).cos()
    }
    fn pattern(&self, x: f64, y: f64) -> (f64, f64) {
        let (sx, cx) = (PI * x).sin_cos();
        let (sy, cy) = (PI * y).sin_cos();
        // sin(2 pi y) = 2 sin(pi y) cos(pi y)
        (-sx * sx * 2.0 * sy * cy, sy * sy * 2.0 * sx * cx)
    }
    fn pattern_gradient(&self, x: f64, y: f64) -> [f64; 4] {
        let (s2x, c2x) = (2.0 * PI * x).sin_cos();
        let (s2y, c2y) = (2.0 * PI * y).sin_cos();
        let (sx, sy) = ((PI * x).sin(), (PI * y).sin());
        [
            -PI * s2x * s2y,
            -2.0 * PI * sx * sx * c2y,
            2.0 * PI * sy * sy * c2x,
            PI * s2y * s2x,
        ]
    }
    fn exact(&self, x0: f64, y0: f64, t: f64) -> Option<(f64, f64)> {
        let k = (t / self.period).round();
        ((t - k * self.period).abs() <= 1e-9 * self.period).then_some((x0, y0))
    }
    fn keeps_unit_square(&self) -> bool {
        // u = 0 on x = 0, 1 and v = 0 on y = 0, 1.
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The analytic gradients against centred differences, and zero divergence.
    #[test]
    fn gradients_match_differences_and_flows_are_solenoidal() {
        let flows: [Box<dyn Flow2d>; 2] = [
            Box::new(SolidRotation {
                axis: [0.5, 0.5],
                period: 3.0,
            }),
            Box::new(SingleVortex { period: 8.0 }),
        ];
        let e = 1e-6;
        for flow in &flows {
            for &(x, y) in &[(0.3, 0.7), (0.81, 0.12), (0.5, 0.5)] {
                let g = flow.pattern_gradient(x, y);
                let (up, vp) = flow.pattern(x + e, y);
                let (um, vm) = flow.pattern(x - e, y);
                let (uq, vq) = flow.pattern(x, y + e);
                let (un, vn) = flow.pattern(x, y - e);
                let fd = [
                    (up - um) / (2.0 * e),
                    (uq - un) / (2.0 * e),
                    (vp - vm) / (2.0 * e),
                    (vq - vn) / (2.0 * e),
                ];
                for k in 0..4 {
                    assert!(
                        (g[k] - fd[k]).abs() < 1e-7,
                        "component {k}: {} vs {}",
                        g[k],
                        fd[k]
                    );
                }
                assert!((g[0] + g[3]).abs() < 1e-12, "divergence {}", g[0] + g[3]);
            }
        }
    }

    #[test]
    fn norm2_is_the_largest_singular_value() {
        assert!((norm2([0.0, -2.0, 2.0, 0.0]) - 2.0).abs() < 1e-15);
        assert!((norm2([3.0, 0.0, 0.0, -1.0]) - 3.0).abs() < 1e-15);
        // [[1, 1], [0, 1]]: sigma_max = golden ratio.
        assert!((norm2([1.0, 1.0, 0.0, 1.0]) - (1.0 + 5f64.sqrt()) / 2.0).abs() < 1e-14);
    }
}
