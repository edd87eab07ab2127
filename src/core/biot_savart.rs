//! Grid-free direct Biot-Savart summation in 2D with Gaussian blobs
//! (Koumoutsakos et al., section 2.2.2; Leonard 1980):
//!
//! ```text
//! u(x) = sum_q Gamma_q / (2 pi) * (-(y - y_q), x - x_q) / r^2 * (1 - exp(-r^2 / (2 sigma^2)))
//! ```
//!
//! which is the exact velocity of the vorticity
//! `sum_q Gamma_q / (2 pi sigma^2) exp(-|x - x_q|^2 / (2 sigma^2))`.
//! The kernel is smooth: at `r = 0` the velocity contribution is 0 and the
//! gradient contribution is the blob's own solid-body rotation.
//!
//! Cost: O(N_targets * N_sources) pair interactions, each about 60 flops
//! (one exponential by a branch-free Cody-Waite + degree-13 polynomial
//! [`exp_neg`], one division; gradients add ~15 flops). The loop over a block
//! of targets is a straight-line map that LLVM vectorises (sources are
//! broadcast one at a time), compiled three times and chosen at run time:
//! baseline SSE2 and AVX2 (same IEEE operations, bitwise identical results)
//! and AVX-512 with fused multiply-adds (agrees to round-off). Blocks of
//! targets are processed in parallel with rayon. Per-target sums run over
//! the sources in index order, so results do not depend on the thread
//! count. Measured with `examples/bench_vic.rs` (N = 1e4), per core of CPU
//! time: AVX2 about 5.5e8-6e8 pair interactions per second for velocities,
//! 3.7e8 with gradients; AVX-512 see the benchmark's output.

use crate::core::isa::{detected_isa, madd, run_with, Isa, IsaKernel};
use crate::core::parallel::for_each_block;
use std::f64::consts::PI;

/// Targets per block: the block's positions and accumulators stay in L1.
const TARGET_BLOCK: usize = 64;

/// Below this `a = r^2 / (2 sigma^2)` the kernel factor
/// `phi(a) = (1 - e^-a)/a` is evaluated by its Taylor series (6 terms,
/// truncation error < 2e-16) to avoid cancellation; above it the direct
/// formula has relative error < 1.2e-14.
const PHI_SERIES_BELOW: f64 = 0.01;

/// Same for `phi'(a)` (gradients): 10 series terms below 0.1.
const DPHI_SERIES_BELOW: f64 = 0.1;

/// Gaussian vortex blobs used as Biot-Savart sources (structure of arrays).
#[derive(Clone, Copy, Debug)]
pub struct Blobs<'a> {
    /// Blob centres, x.
    pub x: &'a [f64],
    /// Blob centres, y.
    pub y: &'a [f64],
    /// Circulation of each blob.
    pub gamma: &'a [f64],
    /// Gaussian core width (standard deviation).
    pub sigma: f64,
}

impl Blobs<'_> {
    fn check(&self) {
        assert!(self.x.len() == self.y.len() && self.x.len() == self.gamma.len());
        assert!(self.sigma > 0.0, "blob core size must be positive");
    }
}

/// `exp(x)` for `x <= 0` (values below -700 are clamped, `exp(-700) ~ 1e-304`),
/// branch-free so that it vectorises: `x = k ln2 + r` (Cody-Waite, two-part
/// ln2), `|r| <= ln2/2`, `exp(r)` by its degree-13 Taylor polynomial
/// (truncation < 5e-18), `2^k` assembled in the exponent bits via the
/// 1.5*2^52 rounding trick. Relative error ~2 ulp over the whole range.
#[inline(always)]
pub fn exp_neg(x: f64) -> f64 {
    exp_neg_with::<false>(x)
}

/// [`exp_neg`] with the multiply-adds fused when `FUSED`.
#[inline(always)]
fn exp_neg_with<const FUSED: bool>(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52
                                                // fdlibm's two-part ln 2: LN2_HI has its low 21 bits zero, so k * LN2_HI
                                                // is exact for |k| < 2^21.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    let x = x.clamp(-700.0, 0.0);
    let t = madd::<FUSED>(x, LOG2E, MAGIC);
    let k = t - MAGIC;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    // Horner, coefficients 1/n!.
    const C: [f64; 14] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5_040.0,
        1.0 / 40_320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
        1.0 / 6_227_020_800.0,
    ];
    let mut p = C[13];
    for c in C[..13].iter().rev() {
        p = madd::<FUSED>(p, r, *c);
    }
    // t's low mantissa bits hold k (two's complement offset by 2^51);
    // k + 1023 lies in [13, 1023] here.
    let scale = f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
    p * scale
}

/// `phi(a) = (1 - exp(-a)) / a`, `phi(0) = 1`, given `e = exp(-a)`.
#[inline(always)]
fn phi<const FUSED: bool>(a: f64, e: f64) -> f64 {
    let m = -a;
    let mut series = 1.0 / 720.0;
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5] {
        series = madd::<FUSED>(series, m, c);
    }
    let series = madd::<FUSED>(series, m, 1.0);
    let direct = (1.0 - e) / a;
    if a < PHI_SERIES_BELOW {
        series
    } else {
        direct
    }
}

/// `phi'(a) = (exp(-a)(1 + a) - 1) / a^2`, `phi'(0) = -1/2`.
#[inline(always)]
fn dphi(a: f64, e: f64) -> f64 {
    // sum_{n>=1} n (-1)^n a^(n-1) / (n+1)!
    let c = [
        -1.0 / 2.0,
        2.0 / 6.0,
        -3.0 / 24.0,
        4.0 / 120.0,
        -5.0 / 720.0,
        6.0 / 5_040.0,
        -7.0 / 40_320.0,
        8.0 / 362_880.0,
        -9.0 / 3_628_800.0,
        10.0 / 39_916_800.0,
    ];
    let mut s = c[9];
    for k in (0..9).rev() {
        s = s * a + c[k];
    }
    let direct = (e * (1.0 + a) - 1.0) / (a * a);
    if a < DPHI_SERIES_BELOW {
        s
    } else {
        direct
    }
}

/// Velocity sums of one block of targets: `(au, av) += K(x_t - x_s) Gamma_s`
/// over all sources, in source order.
#[inline(always)]
fn velocity_block<const FUSED: bool>(
    src: &Blobs,
    inv2s2: f64,
    cg: f64,
    xb: &[f64],
    yb: &[f64],
    au: &mut [f64],
    av: &mut [f64],
) {
    let n = xb.len();
    let (yb, au, av) = (&yb[..n], &mut au[..n], &mut av[..n]);
    for ((&xs, &ys), &gs) in src.x.iter().zip(src.y).zip(src.gamma) {
        let g = gs * cg;
        for k in 0..n {
            let dx = xb[k] - xs;
            let dy = yb[k] - ys;
            let a = madd::<FUSED>(dx, dx, dy * dy) * inv2s2;
            let f = g * phi::<FUSED>(a, exp_neg_with::<FUSED>(-a));
            au[k] = madd::<FUSED>(-dy, f, au[k]);
            av[k] = madd::<FUSED>(dx, f, av[k]);
        }
    }
}

/// Velocity-and-gradient sums of one block of targets; `acc` holds
/// `[u, v, du/dx, du/dy, dv/dx, dv/dy]`.
#[inline(always)]
fn gradient_block<const FUSED: bool>(
    src: &Blobs,
    inv2s2: f64,
    cg: f64,
    xb: &[f64],
    yb: &[f64],
    acc: &mut [[f64; TARGET_BLOCK]; 6],
) {
    let n = xb.len();
    let yb = &yb[..n];
    let [a0, a1, a2, a3, a4, a5] = acc;
    let (a0, a1, a2, a3, a4, a5) = (
        &mut a0[..n],
        &mut a1[..n],
        &mut a2[..n],
        &mut a3[..n],
        &mut a4[..n],
        &mut a5[..n],
    );
    for ((&xs, &ys), &gs) in src.x.iter().zip(src.y).zip(src.gamma) {
        let g = gs * cg;
        // d phi(a)/d(x) = phi'(a) * 2 dx * inv2s2.
        let g2 = 2.0 * g * inv2s2;
        for k in 0..n {
            let dx = xb[k] - xs;
            let dy = yb[k] - ys;
            let a = madd::<FUSED>(dx, dx, dy * dy) * inv2s2;
            let e = exp_neg_with::<FUSED>(-a);
            let f = g * phi::<FUSED>(a, e);
            let fp = g2 * dphi(a, e);
            a0[k] -= dy * f;
            a1[k] += dx * f;
            a2[k] -= dx * dy * fp;
            a3[k] -= f + dy * dy * fp;
            a4[k] += f + dx * dx * fp;
            a5[k] += dx * dy * fp;
        }
    }
}

/// The arguments of a [`velocity_block`] call, for [`run_with`].
struct VelocityBlock<'a> {
    src: &'a Blobs<'a>,
    inv2s2: f64,
    cg: f64,
    xb: &'a [f64],
    yb: &'a [f64],
    au: &'a mut [f64],
    av: &'a mut [f64],
}

impl IsaKernel for VelocityBlock<'_> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        velocity_block::<FUSED>(
            self.src,
            self.inv2s2,
            self.cg,
            self.xb,
            self.yb,
            self.au,
            self.av,
        )
    }
}

/// The arguments of a [`gradient_block`] call, for [`run_with`].
struct GradientBlock<'a> {
    src: &'a Blobs<'a>,
    inv2s2: f64,
    cg: f64,
    xb: &'a [f64],
    yb: &'a [f64],
    acc: &'a mut [[f64; TARGET_BLOCK]; 6],
}

impl IsaKernel for GradientBlock<'_> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        gradient_block::<FUSED>(self.src, self.inv2s2, self.cg, self.xb, self.yb, self.acc)
    }
}

/// [`velocity_block`] with the instruction set `isa` (which must be
/// supported: it comes from [`detected_isa`] or is `Baseline`). AVX2 runs
/// 4 lanes instead of SSE2's 2 with the same IEEE operations (Rust does
/// not contract `a * b + c`), so its results are bitwise those of the
/// baseline; AVX-512 runs 8 lanes with fused multiply-adds.
#[inline]
#[allow(clippy::too_many_arguments)]
fn velocity_block_with(
    isa: Isa,
    src: &Blobs,
    inv2s2: f64,
    cg: f64,
    xb: &[f64],
    yb: &[f64],
    au: &mut [f64],
    av: &mut [f64],
) {
    let k = VelocityBlock {
        src,
        inv2s2,
        cg,
        xb,
        yb,
        au,
        av,
    };
    run_with(isa, k)
}

/// [`gradient_block`] with the instruction set `isa` (see
/// [`velocity_block_with`]).
#[inline]
fn gradient_block_with(
    isa: Isa,
    src: &Blobs,
    inv2s2: f64,
    cg: f64,
    xb: &[f64],
    yb: &[f64],
    acc: &mut [[f64; TARGET_BLOCK]; 6],
) {
    let k = GradientBlock {
        src,
        inv2s2,
        cg,
        xb,
        yb,
        acc,
    };
    run_with(isa, k)
}

/// Velocity induced by `src` at the targets `(xt, yt)` (overwrites `u`, `v`).
/// Uses AVX-512 or AVX2 when the CPU has it (detected at run time), else SSE2.
pub fn biot_savart_2d(src: &Blobs, xt: &[f64], yt: &[f64], u: &mut [f64], v: &mut [f64]) {
    src.check();
    assert!(xt.len() == yt.len() && xt.len() == u.len() && xt.len() == v.len());
    let inv2s2 = 1.0 / (2.0 * src.sigma * src.sigma);
    let cg = inv2s2 / (2.0 * PI);
    let isa = detected_isa();
    for_each_block([u, v], TARGET_BLOCK, &|start, [ub, vb]| {
        let n = ub.len();
        let xb = &xt[start..start + n];
        let yb = &yt[start..start + n];
        let mut au = [0.0f64; TARGET_BLOCK];
        let mut av = [0.0f64; TARGET_BLOCK];
        velocity_block_with(isa, src, inv2s2, cg, xb, yb, &mut au, &mut av);
        ub.copy_from_slice(&au[..n]);
        vb.copy_from_slice(&av[..n]);
    });
}

/// Velocity and its gradient `[du/dx, du/dy, dv/dx, dv/dy]` at the targets.
pub fn biot_savart_2d_with_gradient(
    src: &Blobs,
    xt: &[f64],
    yt: &[f64],
    vel: [&mut [f64]; 2],
    grad: [&mut [f64]; 4],
) {
    src.check();
    let [u, v] = vel;
    let [g0, g1, g2, g3] = grad;
    assert!(xt.len() == yt.len() && xt.len() == u.len());
    let inv2s2 = 1.0 / (2.0 * src.sigma * src.sigma);
    let cg = inv2s2 / (2.0 * PI);
    let isa = detected_isa();
    for_each_block([u, v, g0, g1, g2, g3], TARGET_BLOCK, &|start, out| {
        let n = out[0].len();
        let xb = &xt[start..start + n];
        let yb = &yt[start..start + n];
        let mut acc = [[0.0f64; TARGET_BLOCK]; 6];
        gradient_block_with(isa, src, inv2s2, cg, xb, yb, &mut acc);
        for (o, a) in out.into_iter().zip(acc.iter()) {
            o.copy_from_slice(&a[..n]);
        }
    });
}

/// Largest Frobenius norm of the velocity gradient over the targets (for the
/// Lagrangian CFL condition), computed with [`biot_savart_2d_with_gradient`].
pub fn max_gradient_norm(grad: [&[f64]; 4]) -> f64 {
    let [a, b, c, d] = grad;
    a.iter()
        .zip(b)
        .zip(c.iter().zip(d))
        .fold(0.0f64, |m, ((a, b), (c, d))| {
            m.max(a * a + b * b + c * c + d * d)
        })
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;

    fn naive(src: &Blobs, x: f64, y: f64) -> (f64, f64) {
        let (mut u, mut v) = (0.0, 0.0);
        for q in 0..src.x.len() {
            let dx = x - src.x[q];
            let dy = y - src.y[q];
            let r2 = dx * dx + dy * dy;
            if r2 == 0.0 {
                continue;
            }
            let k =
                src.gamma[q] / (2.0 * PI) / r2 * -(-r2 / (2.0 * src.sigma * src.sigma)).exp_m1();
            u -= dy * k;
            v += dx * k;
        }
        (u, v)
    }

    #[test]
    fn exp_neg_is_accurate_to_a_few_ulp() {
        let mut worst: f64 = 0.0;
        for k in 0..200_000 {
            let x = -(k as f64) * 0.0035 - 1e-9 * (k % 7) as f64;
            let e = exp_neg(x);
            let r = x.exp();
            worst = worst.max(((e - r) / r).abs());
        }
        assert!(worst < 5e-16, "worst relative error {worst:e}");
        assert_eq!(exp_neg(0.0), 1.0);
        assert!(exp_neg(-1e6) < 1e-300 && exp_neg(-1e6) >= 0.0);
    }

    #[test]
    fn matches_naive_sum_to_1e13_and_self_term_vanishes() {
        let mut r = SplitMix64::new(17);
        let n = 700;
        let x: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let y: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let g: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let src = Blobs {
            x: &x,
            y: &y,
            gamma: &g,
            sigma: 0.05,
        };
        // Targets: the sources themselves (r = 0 terms) and near-coincident points.
        let mut tx = x.clone();
        let mut ty = y.clone();
        tx.extend(x.iter().map(|v| v + 1e-7));
        ty.extend(y.iter().map(|v| v - 3e-6));
        let mut u = vec![0.0; tx.len()];
        let mut v = vec![0.0; tx.len()];
        biot_savart_2d(&src, &tx, &ty, &mut u, &mut v);
        let mut num = 0.0;
        let mut den = 0.0;
        for k in 0..tx.len() {
            let (ue, ve) = naive(&src, tx[k], ty[k]);
            num += (u[k] - ue).powi(2) + (v[k] - ve).powi(2);
            den += ue * ue + ve * ve;
            assert!(u[k].is_finite() && v[k].is_finite());
        }
        let rel = (num / den).sqrt();
        assert!(rel < 1e-13, "relative L2 difference to naive sum {rel:e}");
        // A single blob induces nothing on itself.
        let one = Blobs {
            x: &[0.3],
            y: &[0.2],
            gamma: &[1.0],
            sigma: 0.1,
        };
        let (mut a, mut b) = ([1.0], [1.0]);
        biot_savart_2d(&one, &[0.3], &[0.2], &mut a, &mut b);
        assert_eq!((a[0], b[0]), (0.0, 0.0));
    }

    /// The AVX2 and baseline kernels perform the same IEEE operations; the
    /// AVX-512 kernel fuses multiply-adds and agrees to round-off.
    #[test]
    fn vector_kernels_match_the_baseline() {
        let mut r = SplitMix64::new(23);
        let n = 300;
        let x: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let y: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let g: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let src = Blobs {
            x: &x,
            y: &y,
            gamma: &g,
            sigma: 0.1,
        };
        let (xb, yb) = (&x[..TARGET_BLOCK], &y[..TARGET_BLOCK]);
        let (mut a1, mut b1) = ([0.0; TARGET_BLOCK], [0.0; TARGET_BLOCK]);
        velocity_block::<false>(&src, 50.0, 7.9, xb, yb, &mut a1, &mut b1);
        let mut acc1 = [[0.0; TARGET_BLOCK]; 6];
        gradient_block::<false>(&src, 50.0, 7.9, xb, yb, &mut acc1);
        assert_eq!(a1, acc1[0]);
        let isa = detected_isa();
        if isa != Isa::Baseline {
            let (mut a2, mut b2) = ([0.0; TARGET_BLOCK], [0.0; TARGET_BLOCK]);
            velocity_block_with(Isa::Avx2, &src, 50.0, 7.9, xb, yb, &mut a2, &mut b2);
            assert!(a1 == a2 && b1 == b2, "AVX2 velocity differs");
            let mut acc2 = [[0.0; TARGET_BLOCK]; 6];
            gradient_block_with(Isa::Avx2, &src, 50.0, 7.9, xb, yb, &mut acc2);
            assert!(acc1 == acc2, "AVX2 gradient differs");
        }
        if isa == Isa::Avx512 {
            // Fused multiply-adds round differently: agreement to round-off.
            let (mut a3, mut b3) = ([0.0; TARGET_BLOCK], [0.0; TARGET_BLOCK]);
            velocity_block_with(isa, &src, 50.0, 7.9, xb, yb, &mut a3, &mut b3);
            let mut acc3 = [[0.0; TARGET_BLOCK]; 6];
            gradient_block_with(isa, &src, 50.0, 7.9, xb, yb, &mut acc3);
            let scale = a1.iter().chain(&b1).fold(0.0f64, |m, v| m.max(v.abs()));
            let worst = a1
                .iter()
                .zip(&a3)
                .chain(b1.iter().zip(&b3))
                .chain(acc1.iter().flatten().zip(acc3.iter().flatten()))
                .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
            assert!(
                worst <= 1e-13 * scale,
                "AVX-512 differs by {worst:e} (scale {scale:e})"
            );
        }
    }

    #[test]
    fn far_field_is_point_vortex_and_core_is_solid_body() {
        let one = Blobs {
            x: &[0.0],
            y: &[0.0],
            gamma: &[2.0],
            sigma: 0.1,
        };
        let (mut u, mut v) = ([0.0], [0.0]);
        biot_savart_2d(&one, &[3.0], &[0.0], &mut u, &mut v);
        assert!((v[0] - 2.0 / (2.0 * PI * 3.0)).abs() < 1e-15 && u[0].abs() < 1e-18);
        // Gradient at the centre: omega/2 solid-body rotation, omega = Gamma/(2 pi sigma^2).
        let (mut u, mut v) = ([0.0], [0.0]);
        let mut g = [[0.0]; 4];
        let [g0, g1, g2, g3] = &mut g;
        biot_savart_2d_with_gradient(&one, &[0.0], &[0.0], [&mut u, &mut v], [g0, g1, g2, g3]);
        let om = 2.0 / (2.0 * PI * 0.01);
        assert!(
            (g[1][0] + om / 2.0).abs() < 1e-12 * om,
            "du/dy {} vs {}",
            g[1][0],
            -om / 2.0
        );
        assert!((g[2][0] - om / 2.0).abs() < 1e-12 * om);
        assert!(g[0][0].abs() < 1e-12 && g[3][0].abs() < 1e-12);
    }

    #[test]
    fn gradient_matches_finite_differences_of_velocity() {
        let mut r = SplitMix64::new(5);
        let n = 50;
        let x: Vec<f64> = (0..n).map(|_| r.uniform(-0.5, 0.5)).collect();
        let y: Vec<f64> = (0..n).map(|_| r.uniform(-0.5, 0.5)).collect();
        let g: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let src = Blobs {
            x: &x,
            y: &y,
            gamma: &g,
            sigma: 0.2,
        };
        let tx: Vec<f64> = (0..40).map(|_| r.uniform(-0.8, 0.8)).collect();
        let ty: Vec<f64> = (0..40).map(|_| r.uniform(-0.8, 0.8)).collect();
        let m = tx.len();
        let (mut u, mut v) = (vec![0.0; m], vec![0.0; m]);
        let mut gr = vec![vec![0.0; m]; 4];
        {
            let [a, b, c, d] = &mut gr[..] else {
                unreachable!()
            };
            biot_savart_2d_with_gradient(&src, &tx, &ty, [&mut u, &mut v], [a, b, c, d]);
        }
        let d = 1e-5;
        let shift = |sx: f64, sy: f64| {
            let xs: Vec<f64> = tx.iter().map(|a| a + sx).collect();
            let ys: Vec<f64> = ty.iter().map(|a| a + sy).collect();
            let (mut uu, mut vv) = (vec![0.0; m], vec![0.0; m]);
            biot_savart_2d(&src, &xs, &ys, &mut uu, &mut vv);
            (uu, vv)
        };
        let (uxp, vxp) = shift(d, 0.0);
        let (uxm, vxm) = shift(-d, 0.0);
        let (uyp, vyp) = shift(0.0, d);
        let (uym, vym) = shift(0.0, -d);
        for k in 0..m {
            let fd = [
                (uxp[k] - uxm[k]) / (2.0 * d),
                (uyp[k] - uym[k]) / (2.0 * d),
                (vxp[k] - vxm[k]) / (2.0 * d),
                (vyp[k] - vym[k]) / (2.0 * d),
            ];
            for c in 0..4 {
                assert!(
                    (fd[c] - gr[c][k]).abs() < 1e-7,
                    "target {k} comp {c}: {} vs {}",
                    gr[c][k],
                    fd[c]
                );
            }
            // Incompressible.
            assert!((gr[0][k] + gr[3][k]).abs() < 1e-12);
        }
        assert!(max_gradient_norm([&gr[0], &gr[1], &gr[2], &gr[3]]) > 0.0);
    }
}
