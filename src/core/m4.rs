//! The M4' interpolation kernel of Monaghan (1985).
//!
//! ```text
//!            | 1 - 5/2 x^2 + 3/2 |x|^3          |x| < 1
//! M4'(x) =   | 1/2 (2 - |x|)^2 (1 - |x|)        1 <= |x| < 2
//!            | 0                                 |x| >= 2
//! ```
//!
//! It is the standard particle-mesh and remeshing kernel of remeshed vortex
//! methods (Koumoutsakos, Cottet & Rossinelli, "Flow simulations using
//! particles", section 2.3.2): it is interpolating (M4'(0) = 1, M4'(+-1) =
//! M4'(+-2) = 0), so particles sitting on grid nodes are mapped to themselves,
//! and its discrete moments of order 0, 1 and 2 equal those of the Dirac
//! distribution, so P2M/remeshing conserve circulation, linear and angular
//! impulse and M2P reproduces polynomials up to degree 2 exactly (third-order
//! interpolation). It is C^1, so interpolated fields have continuous first
//! derivatives.
//!
//! In d dimensions the kernel is the tensor product of the 1D weights: 4 nodes
//! per particle in 1D, 16 in 2D, 64 in 3D.

/// Support half-width of M4' in grid cells.
pub const SUPPORT: f64 = 2.0;

/// Number of nodes touched per dimension.
pub const NODES: usize = 4;

/// The kernel M4'(x), x in units of the grid spacing.
#[inline]
pub fn m4(x: f64) -> f64 {
    let a = x.abs();
    if a < 1.0 {
        1.0 - 2.5 * a * a + 1.5 * a * a * a
    } else if a < 2.0 {
        let b = 2.0 - a;
        0.5 * b * b * (1.0 - a)
    } else {
        0.0
    }
}

/// Weights of the 4 nodes `i-1, i, i+1, i+2` around a point at `i + t`,
/// `t` in `[0, 1)`: `[M4'(1+t), M4'(t), M4'(1-t), M4'(2-t)]`.
///
/// Written as polynomials in `t` without branches so that the hot P2M/M2P
/// loops vectorise and so that sum(w) = 1 holds to round-off.
#[inline(always)]
pub fn weights(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    let s = 1.0 - t;
    let w0 = -0.5 * t * s * s;
    let w3 = -0.5 * t2 * s;
    let w1 = 1.0 - 2.5 * t2 + 1.5 * t3;
    // w2 = M4'(1-t); computing it as 1 - (w0 + w1 + w3) would hide errors,
    // so use the polynomial and let the tests check the partition of unity.
    let w2 = 0.5 * t * (1.0 + 4.0 * t - 3.0 * t2);
    [w0, w1, w2, w3]
}

/// `floor(s)` as an integer (exact for `|s| < 2^62`, saturating beyond and
/// 0 for NaN), without calling libm:
/// on the baseline x86-64 target `f64::floor` is a library call (no SSE4.1
/// `roundsd`), which costs ~10% of a P2M. Truncation plus a correction for
/// negative non-integers is exact.
#[inline(always)]
pub fn floor_i64(s: f64) -> i64 {
    let t = s as i64;
    t.saturating_sub(i64::from((t as f64) > s))
}

/// Stencil of a point at grid coordinate `s` (position in units of the grid
/// spacing, measured from node 0): returns the index of the first of the 4
/// nodes (`floor(s) - 1`) and their weights.
#[inline(always)]
pub fn stencil(s: f64) -> (i64, [f64; 4]) {
    let f = floor_i64(s);
    (f - 1, weights(s - f as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_match_kernel_and_form_partition_of_unity() {
        for k in 0..=1000 {
            let t = k as f64 / 1000.0 * 0.999_999;
            let w = weights(t);
            let direct = [m4(1.0 + t), m4(t), m4(1.0 - t), m4(2.0 - t)];
            for a in 0..4 {
                assert!(
                    (w[a] - direct[a]).abs() < 1e-15,
                    "t={t} a={a} {} vs {}",
                    w[a],
                    direct[a]
                );
            }
            let s: f64 = w.iter().sum();
            assert!((s - 1.0).abs() < 1e-15, "sum of weights {s} at t={t}");
        }
    }

    #[test]
    fn fast_floor_matches_floor() {
        for &s in &[
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            3.999_999,
            -3.000_001,
            1e12 + 0.5,
            -1e12 - 0.5,
            -1e-300,
        ] {
            assert_eq!(floor_i64(s), s.floor() as i64, "s = {s}");
        }
    }

    #[test]
    fn kernel_is_interpolating_and_compact() {
        assert_eq!(m4(0.0), 1.0);
        assert_eq!(m4(1.0), 0.0);
        assert_eq!(m4(-1.0), 0.0);
        assert_eq!(m4(2.0), 0.0);
        assert_eq!(m4(2.5), 0.0);
        assert_eq!(weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    /// Discrete moments sum_k w_k (x_k - s)^m for m = 0, 1, 2 equal 1, 0, 0
    /// and the third moment does not vanish (so the order claim is sharp).
    #[test]
    fn moments_0_1_2_are_exact_third_is_not() {
        let mut max_m3: f64 = 0.0;
        for k in 0..500 {
            let s = -3.0 + k as f64 * 0.0137;
            let (i0, w) = stencil(s);
            let mut m = [0.0f64; 4];
            for (a, wa) in w.iter().enumerate() {
                let d = (i0 + a as i64) as f64 - s;
                m[0] += wa;
                m[1] += wa * d;
                m[2] += wa * d * d;
                m[3] += wa * d * d * d;
            }
            assert!((m[0] - 1.0).abs() < 1e-14, "m0 {} at s={s}", m[0]);
            assert!(m[1].abs() < 1e-14, "m1 {} at s={s}", m[1]);
            assert!(m[2].abs() < 1e-14, "m2 {} at s={s}", m[2]);
            max_m3 = max_m3.max(m[3].abs());
        }
        assert!(
            max_m3 > 1e-3,
            "third moment unexpectedly vanishes: {max_m3}"
        );
    }

    /// Interpolation reproduces quadratics exactly but not cubics.
    #[test]
    fn reproduces_quadratics() {
        let q = |x: f64| 0.3 - 1.7 * x + 0.45 * x * x;
        let c = |x: f64| x * x * x;
        let mut cubic_err: f64 = 0.0;
        for k in 0..300 {
            let s = 2.0 + k as f64 * 0.0311;
            let (i0, w) = stencil(s);
            let mut vq = 0.0;
            let mut vc = 0.0;
            for (a, wa) in w.iter().enumerate() {
                let x = (i0 + a as i64) as f64;
                vq += wa * q(x);
                vc += wa * c(x);
            }
            assert!(
                (vq - q(s)).abs() < 1e-12,
                "quadratic at s={s}: {vq} vs {}",
                q(s)
            );
            cubic_err = cubic_err.max((vc - c(s)).abs());
        }
        assert!(cubic_err > 1e-3, "cubic reproduced?! {cubic_err}");
    }
}
