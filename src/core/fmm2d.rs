//! 2D fast multipole method (Greengard & Rokhlin 1987) for the Biot-Savart
//! sum of Gaussian vortex blobs, with error control.
//!
//! With `z = x + i y`, the singular part of the velocity is a Cauchy sum,
//!
//! ```text
//! u - i v = -i/(2 pi) f(z),   f(z) = sum_q Gamma_q / (z - z_q),
//! ```
//!
//! and the blob kernel multiplies each pair by `1 - exp(-r^2 / (2 sigma^2))`.
//! Far from a box (centre `c`, scale `s` = half side) `f` is the multipole
//! series `(1/s) sum_k A_k (s/(z-c))^(k+1)`, `A_k = sum_q Gamma_q ((z_q-c)/s)^k`;
//! inside a box it is the local series `sum_m B_m ((z-c)/s)^m`.
//!
//! Far field: a dual-tree traversal builds, for every target box A, the list
//! of source boxes B that are well separated, `rho_B <= theta (d - rho_A)`
//! and `rho_A <= theta (d - rho_B)` (tight radii `rho` about the box
//! centres, `d = |c_A - c_B|`), and where the regularisation is negligible,
//! `exp(-d_min^2 / (2 sigma^2)) <= tol / 2` with `d_min = |c_A - c_B| -
//! rho_A - rho_B` the least distance of any pair. Boxes failing either test
//! are split (the larger first) down to leaf pairs, which are summed
//! directly with the exact blob kernel (P2P): a large `sigma` widens the near
//! field, it never makes the result wrong. Leaf pairs farther apart than
//! `sigma sqrt(80)` (blob correction < 4e-18) use the cheaper singular
//! kernel.
//!
//! Error bound: for one accepted pair, truncating the multipole of B after
//! `p` terms misses at most `S r1^p / ((d - rho_A)(1 - r1))`, `r1 = rho_B /
//! (d - rho_A) <= theta`, and truncating the local expansion (of the
//! truncated multipole) after `p` terms misses at most `S r2^p / ((d -
//! rho_B)(1 - r2))`, `r2 = rho_A / (d - rho_B) <= theta` (sum the omitted
//! double series with `sum_k C(m+k, k) x^k = (1-x)^-(m+1)`), `S = sum_B
//! |Gamma_q|`. M2M and L2L are exact on truncated series. `p` is the
//! smallest order with `2 theta^p / (1 - theta) <= tol / 2`: every far
//! interaction is accurate to `tol/2` relative to `S / (d - max rho)`, the
//! largest absolute value it could have (and the neglected regularisation
//! to `tol/2`).
//!
//! Passes (rayon over boxes in each): P2M at leaves, M2M upward by level,
//! M2L over the interaction lists, L2L downward by level, L2P + P2P at
//! leaves. The plan (tree, lists) lives in [`Fmm2d`] and its buffers are
//! reused between evaluations; the kernels themselves allocate nothing.

use crate::core::biot_savart::exp_neg;
use crate::core::quadtree::{Node, QuadTree};
use rayon::prelude::*;
use std::f64::consts::PI;

/// Largest supported number of expansion terms.
pub const PMAX: usize = 64;

/// Opening parameter of the FMM (well-separatedness ratio).
pub const FMM_THETA: f64 = 0.5;

/// Smallest tolerance honoured (close to double precision round-off).
pub const MIN_TOLERANCE: f64 = 1e-14;

/// Below this `a = r^2/(2 sigma^2)` the factor `(1 - e^-a)/a` is taken from
/// its Taylor series (error < 2e-16), avoiding cancellation.
const PHI_SERIES_BELOW: f64 = 0.01;

/// Parameters of the fast summation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FmmParams {
    /// Requested relative accuracy (clamped to `[1e-14, 0.1]`).
    pub tolerance: f64,
    /// Largest number of particles in a leaf box (default 40: least CPU
    /// time at N = 1e6, tolerance 1e-6, uniform points, on the dev machine).
    pub leaf_size: usize,
    /// Gaussian core width of the blobs (> 0).
    pub sigma: f64,
}

impl Default for FmmParams {
    fn default() -> Self {
        Self {
            tolerance: 1e-6,
            leaf_size: 40,
            sigma: 1e-2,
        }
    }
}

/// Invalid input to a fast summation.
#[derive(Clone, Debug, PartialEq)]
pub enum FastSumError {
    /// The input and output slices differ in length.
    LengthMismatch,
    /// A coordinate or circulation is NaN or infinite.
    NonFinite,
    /// A parameter is out of range (the message says which).
    InvalidParams(&'static str),
    /// More particles than 32-bit indices address.
    TooManyParticles,
}

impl std::fmt::Display for FastSumError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::LengthMismatch => write!(f, "input and output slices differ in length"),
            Self::NonFinite => write!(f, "non-finite coordinate or circulation"),
            Self::InvalidParams(m) => write!(f, "invalid parameter: {m}"),
            Self::TooManyParticles => write!(f, "too many particles (max 2^32 - 2)"),
        }
    }
}

impl std::error::Error for FastSumError {}

/// What an evaluation did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Diagnostics {
    /// Number of particles.
    pub n: usize,
    /// Tree depth (deepest level, root = 0).
    pub depth: usize,
    /// Number of leaf boxes.
    pub leaves: usize,
    /// Number of boxes.
    pub nodes: usize,
    /// Expansion order (number of terms `p`).
    pub order: usize,
    /// Opening / separation parameter used.
    pub theta: f64,
    /// Far-field interactions (M2L pairs for the FMM, particle-box for the treecode).
    pub far_interactions: usize,
    /// Near-field particle pairs summed directly.
    pub near_pairs: usize,
}

/// Minimal complex number for the expansions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct C64 {
    pub re: f64,
    pub im: f64,
}

impl C64 {
    #[inline(always)]
    pub(crate) const fn new(re: f64, im: f64) -> Self {
        Self { re, im }
    }
    #[inline(always)]
    pub(crate) fn mul(self, o: Self) -> Self {
        Self::new(
            self.re * o.re - self.im * o.im,
            self.re * o.im + self.im * o.re,
        )
    }
    #[inline(always)]
    pub(crate) fn add(self, o: Self) -> Self {
        Self::new(self.re + o.re, self.im + o.im)
    }
    #[inline(always)]
    pub(crate) fn scale(self, a: f64) -> Self {
        Self::new(self.re * a, self.im * a)
    }
    #[inline(always)]
    pub(crate) fn inv(self) -> Self {
        let d = 1.0 / (self.re * self.re + self.im * self.im);
        Self::new(self.re * d, -self.im * d)
    }
}

/// Smallest expansion order with `factor * theta^p / (1 - theta) <= eps`
/// (`eps` clamped to `[1e-14 / 2, 0.1]`), at most [`PMAX`].
pub fn order_for(eps: f64, theta: f64, factor: f64) -> usize {
    let eps = eps.clamp(0.5 * MIN_TOLERANCE, 0.1);
    let p = ((eps * (1.0 - theta) / factor).ln() / theta.ln()).ceil();
    (p as usize).clamp(2, PMAX)
}

/// Distance beyond which `exp(-r^2/(2 sigma^2)) <= eps`.
pub fn regularisation_radius(sigma: f64, eps: f64) -> f64 {
    sigma * (2.0 * (1.0 / eps.clamp(1e-300, 0.5)).ln()).sqrt()
}

/// Table `C(m + k, k)` for `m, k < p` (row-major, symmetric).
pub(crate) fn binomial_table(p: usize, out: &mut Vec<f64>) {
    out.clear();
    out.resize(p * p, 1.0);
    for m in 1..p {
        for k in 1..p {
            out[m * p + k] = out[(m - 1) * p + k] + out[m * p + k - 1];
        }
    }
}

/// P2M: multipole coefficients of sources `(x, y, g)` about `(cx, cy)` with
/// scale `s` (overwrites `out`, `p = out.len()` terms). Cost O(n p).
pub(crate) fn p2m(x: &[f64], y: &[f64], g: &[f64], cx: f64, cy: f64, s: f64, out: &mut [C64]) {
    out.fill(C64::default());
    let is = 1.0 / s;
    for ((&xq, &yq), &gq) in x.iter().zip(y).zip(g) {
        let w = C64::new((xq - cx) * is, (yq - cy) * is);
        let mut t = C64::new(gq, 0.0);
        for o in out.iter_mut() {
            *o = o.add(t);
            t = t.mul(w);
        }
    }
}

/// M2M: adds to `parent` (scale `s0`) the child's multipole (scale `s1`,
/// centre offset `(dx, dy)` = child - parent). Cost O(p^2).
pub(crate) fn m2m(child: &[C64], dx: f64, dy: f64, s1: f64, s0: f64, parent: &mut [C64]) {
    let p = child.len();
    let d = C64::new(dx / s0, dy / s0);
    let r = s1 / s0;
    let mut alpha = [C64::default(); PMAX];
    let mut dp = [C64::default(); PMAX];
    let mut rj = 1.0;
    let mut dk = C64::new(1.0, 0.0);
    for j in 0..p {
        alpha[j] = child[j].scale(rj);
        dp[j] = dk;
        rj *= r;
        dk = dk.mul(d);
    }
    // A0_k += sum_j C(k, j) alpha_j d^(k-j), binomials by the Pascal recurrence.
    for (k, out) in parent.iter_mut().enumerate().take(p) {
        let mut c = 1.0; // C(k, j)
        let mut acc = C64::default();
        for j in 0..=k {
            acc = acc.add(alpha[j].mul(dp[k - j]).scale(c));
            c = c * (k - j) as f64 / (j + 1) as f64;
        }
        *out = out.add(acc);
    }
}

/// M2L: adds to the local expansion `local` of box A (scale `sa`) the field
/// of the multipole `mp` of box B (scale `sb`), with `D = c_A - c_B`.
/// `binom` from [`binomial_table`]. Cost 2p complex products + p^2 real x
/// complex FMAs (the inner axpy vectorises).
pub(crate) fn m2l(
    mp: &[C64],
    sb: f64,
    dx: f64,
    dy: f64,
    sa: f64,
    binom: &[f64],
    local: &mut [C64],
) {
    let p = mp.len();
    let t = C64::new(dx, dy).inv();
    let tb = t.scale(sb);
    let mut ar = [0.0f64; PMAX];
    let mut ai = [0.0f64; PMAX];
    let mut pw = C64::new(1.0, 0.0);
    for k in 0..p {
        let a = mp[k].mul(pw);
        ar[k] = a.re;
        ai[k] = a.im;
        pw = pw.mul(tb);
    }
    let mut br = [0.0f64; PMAX];
    let mut bi = [0.0f64; PMAX];
    let (br, bi) = (&mut br[..p], &mut bi[..p]);
    for k in 0..p {
        let row = &binom[k * p..k * p + p];
        let (xr, xi) = (ar[k], ai[k]);
        for ((b_r, b_i), &c) in br.iter_mut().zip(bi.iter_mut()).zip(row) {
            *b_r += c * xr;
            *b_i += c * xi;
        }
    }
    // B_m += t (-sa t)^m beta_m.
    let q = t.scale(-sa);
    let mut pw = t;
    for m in 0..p {
        local[m] = local[m].add(pw.mul(C64::new(br[m], bi[m])));
        pw = pw.mul(q);
    }
}

/// L2L: adds to `child` (scale `s1`) the parent's local expansion (scale
/// `s0`), `(dx, dy)` = child centre - parent centre. Cost O(p^2) (Taylor
/// shift by repeated synthetic division).
pub(crate) fn l2l(parent: &[C64], dx: f64, dy: f64, s0: f64, s1: f64, child: &mut [C64]) {
    let p = parent.len();
    let d = C64::new(dx / s0, dy / s0);
    let mut b = [C64::default(); PMAX];
    b[..p].copy_from_slice(parent);
    for i in 0..p.saturating_sub(1) {
        for j in (i..p - 1).rev() {
            b[j] = b[j].add(d.mul(b[j + 1]));
        }
    }
    let r = s1 / s0;
    let mut rj = 1.0;
    for j in 0..p {
        child[j] = child[j].add(b[j].scale(rj));
        rj *= r;
    }
}

/// L2P: value of the local expansion at `(x, y)`. Cost O(p) (Horner).
#[inline]
pub(crate) fn l2p(local: &[C64], cx: f64, cy: f64, s: f64, x: f64, y: f64) -> C64 {
    let is = 1.0 / s;
    let w = C64::new((x - cx) * is, (y - cy) * is);
    let mut acc = C64::default();
    for &b in local.iter().rev() {
        acc = acc.mul(w).add(b);
    }
    acc
}

/// M2P: value of the multipole expansion at `(x, y)` (outside the box).
/// Cost O(p) (Horner in `s/(z - c)`).
#[inline]
pub(crate) fn m2p(mp: &[C64], cx: f64, cy: f64, s: f64, x: f64, y: f64) -> C64 {
    let dz = C64::new(x - cx, y - cy).inv();
    let t = dz.scale(s);
    let mut acc = C64::default();
    for &a in mp.iter().rev() {
        acc = acc.mul(t).add(a);
    }
    acc.mul(dz)
}

/// P2P: adds to the velocities `(u, v)` of targets `(xt, yt)` the exact blob
/// velocity of sources `(xs, ys, gs)`; `inv2s2 = 1/(2 sigma^2)`. Zero for
/// coincident pairs. Cost ~45 flops per pair (one exp polynomial, one
/// division); the target loop is branch free and vectorises.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn p2p(
    xs: &[f64],
    ys: &[f64],
    gs: &[f64],
    xt: &[f64],
    yt: &[f64],
    inv2s2: f64,
    u: &mut [f64],
    v: &mut [f64],
) {
    let c = inv2s2 / (2.0 * PI);
    let n = xt.len().min(yt.len()).min(u.len()).min(v.len());
    let (xt, yt, u, v) = (&xt[..n], &yt[..n], &mut u[..n], &mut v[..n]);
    for ((&xq, &yq), &gq) in xs.iter().zip(ys).zip(gs) {
        let g = gq * c;
        for (((&xi, &yi), ui), vi) in xt.iter().zip(yt).zip(u.iter_mut()).zip(v.iter_mut()) {
            let dx = xi - xq;
            let dy = yi - yq;
            let a = (dx * dx + dy * dy) * inv2s2;
            let e = exp_neg(-a);
            let series = 1.0
                - a * (0.5
                    - a * (1.0 / 6.0 - a * (1.0 / 24.0 - a * (1.0 / 120.0 - a * (1.0 / 720.0)))));
            let direct = (1.0 - e) / a;
            let ph = if a < PHI_SERIES_BELOW { series } else { direct };
            let f = g * ph;
            *ui -= dy * f;
            *vi += dx * f;
        }
    }
}

/// Exponent beyond which the blob correction `exp(-a)` (< 4.3e-18) is
/// below double precision round-off and P2P uses the singular kernel.
pub(crate) const SINGULAR_BEYOND: f64 = 40.0;

/// P2P with the singular kernel `Gamma/(2 pi r^2)`, for box pairs whose
/// least distance `r` has `r^2/(2 sigma^2) >= SINGULAR_BEYOND` (so no
/// coincident pairs and a blob correction below round-off). Cost ~12 flops
/// per pair (one division); vectorises.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn p2p_singular(
    xs: &[f64],
    ys: &[f64],
    gs: &[f64],
    xt: &[f64],
    yt: &[f64],
    u: &mut [f64],
    v: &mut [f64],
) {
    let c = 1.0 / (2.0 * PI);
    let n = xt.len().min(yt.len()).min(u.len()).min(v.len());
    let (xt, yt, u, v) = (&xt[..n], &yt[..n], &mut u[..n], &mut v[..n]);
    for ((&xq, &yq), &gq) in xs.iter().zip(ys).zip(gs) {
        let g = gq * c;
        for (((&xi, &yi), ui), vi) in xt.iter().zip(yt).zip(u.iter_mut()).zip(v.iter_mut()) {
            let dx = xi - xq;
            let dy = yi - yq;
            let f = g / (dx * dx + dy * dy);
            *ui -= dy * f;
            *vi += dx * f;
        }
    }
}

/// Near-field sum of source box `nb` on target box `na` (sorted arrays),
/// choosing the singular kernel where the blob correction is below
/// round-off for every pair.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn p2p_boxes(
    na: &Node,
    nb: &Node,
    xs: &[f64],
    ys: &[f64],
    gs: &[f64],
    inv2s2: f64,
    u: &mut [f64],
    v: &mut [f64],
) {
    let r = nb.start as usize..nb.end as usize;
    let t = na.start as usize..na.end as usize;
    let dmin = (na.cx - nb.cx).hypot(na.cy - nb.cy) - na.radius - nb.radius;
    if dmin > 0.0 && dmin * dmin * inv2s2 >= SINGULAR_BEYOND {
        p2p_singular(
            &xs[r.clone()],
            &ys[r.clone()],
            &gs[r],
            &xs[t.clone()],
            &ys[t],
            u,
            v,
        );
    } else {
        p2p(
            &xs[r.clone()],
            &ys[r.clone()],
            &gs[r],
            &xs[t.clone()],
            &ys[t],
            inv2s2,
            u,
            v,
        );
    }
}

/// Checks lengths, finiteness and parameters shared by the fast sums.
pub(crate) fn validate(
    params: &FmmParams,
    x: &[f64],
    y: &[f64],
    gamma: &[f64],
    u: &[f64],
    v: &[f64],
) -> Result<(), FastSumError> {
    let n = x.len();
    if y.len() != n || gamma.len() != n || u.len() != n || v.len() != n {
        return Err(FastSumError::LengthMismatch);
    }
    if n >= u32::MAX as usize - 1 {
        return Err(FastSumError::TooManyParticles);
    }
    let inv2s2 = 1.0 / (2.0 * params.sigma * params.sigma);
    if !(params.sigma > 0.0 && params.sigma.is_finite() && inv2s2.is_finite()) {
        return Err(FastSumError::InvalidParams(
            "sigma must be positive, finite and above 1e-154",
        ));
    }
    if params.tolerance.is_nan() || params.tolerance <= 0.0 {
        return Err(FastSumError::InvalidParams("tolerance must be positive"));
    }
    if params.leaf_size == 0 {
        return Err(FastSumError::InvalidParams("leaf_size must be at least 1"));
    }
    let finite = x
        .par_iter()
        .zip(y)
        .zip(gamma)
        .all(|((a, b), c)| a.is_finite() && b.is_finite() && c.is_finite());
    if !finite {
        return Err(FastSumError::NonFinite);
    }
    Ok(())
}

/// Upward pass shared by the FMM and the treecode: P2M at leaves, M2M by
/// level from the deepest. `mp` holds `p` terms per node. Cost O(N p +
/// nodes p^2), parallel over the boxes of each level.
pub(crate) fn upward_pass(tree: &QuadTree, gs: &[f64], p: usize, mp: &mut [C64]) {
    let nodes = &tree.nodes;
    let nl = tree.level_start.len() - 1;
    for l in (0..nl).rev() {
        let (ls, le) = (tree.level_start[l], tree.level_start[l + 1]);
        let (lo, hi) = mp.split_at_mut(le * p);
        let hi: &[C64] = hi;
        lo[ls * p..]
            .par_chunks_mut(p)
            .enumerate()
            .for_each(|(k, out)| {
                let nd = &nodes[ls + k];
                if nd.is_leaf() {
                    let r = nd.start as usize..nd.end as usize;
                    p2m(
                        &tree.xs[r.clone()],
                        &tree.ys[r.clone()],
                        &gs[r],
                        nd.cx,
                        nd.cy,
                        nd.half,
                        out,
                    );
                } else {
                    out.fill(C64::default());
                    for c in nd.children() {
                        let ch = &nodes[c];
                        let off = (c - le) * p;
                        m2m(
                            &hi[off..off + p],
                            ch.cx - nd.cx,
                            ch.cy - nd.cy,
                            ch.half,
                            nd.half,
                            out,
                        );
                    }
                }
            });
    }
}

/// Splits the sorted output arrays by the leaves (in Morton order) and calls
/// `f(leaf index, leaf, u_leaf, v_leaf)` in parallel; allocation free.
pub(crate) fn for_each_leaf<F>(tree: &QuadTree, u: &mut [f64], v: &mut [f64], f: &F)
where
    F: Fn(usize, &Node, &mut [f64], &mut [f64]) + Sync,
{
    fn rec<F>(tree: &QuadTree, leaves: &[u32], off: usize, u: &mut [f64], v: &mut [f64], f: &F)
    where
        F: Fn(usize, &Node, &mut [f64], &mut [f64]) + Sync,
    {
        if leaves.len() == 1 {
            f(leaves[0] as usize, &tree.nodes[leaves[0] as usize], u, v);
            return;
        }
        if leaves.is_empty() {
            return;
        }
        let mid = leaves.len() / 2;
        let split = tree.nodes[leaves[mid] as usize].start as usize - off;
        let (u0, u1) = u.split_at_mut(split);
        let (v0, v1) = v.split_at_mut(split);
        rayon::join(
            || rec(tree, &leaves[..mid], off, u0, v0, f),
            || rec(tree, &leaves[mid..], off + split, u1, v1, f),
        );
    }
    rec(tree, &tree.leaves, 0, u, v, f);
}

/// Scatters the sorted results back to the original particle order.
/// Cost O(N), serial (a scatter; ~1 ms per million particles).
pub(crate) fn unsort(perm: &[u32], us: &[f64], vs: &[f64], u: &mut [f64], v: &mut [f64]) {
    for ((&p, &a), &b) in perm.iter().zip(us).zip(vs) {
        u[p as usize] = a;
        v[p as usize] = b;
    }
}

/// Fast multipole evaluator; holds the plan buffers between calls.
#[derive(Clone, Debug)]
pub struct Fmm2d {
    params: FmmParams,
    theta: f64,
    tree: QuadTree,
    gs: Vec<f64>,
    mp: Vec<C64>,
    local: Vec<C64>,
    binom: Vec<f64>,
    m2l_list: Vec<Vec<u32>>,
    p2p_list: Vec<Vec<u32>>,
    down: Vec<Vec<u32>>,
    stacks: Vec<Vec<u32>>,
    us: Vec<f64>,
    vs: Vec<f64>,
}

impl Fmm2d {
    /// New evaluator with the given parameters (checked at evaluation).
    pub fn new(params: FmmParams) -> Self {
        Self {
            params,
            theta: FMM_THETA,
            tree: QuadTree::new(),
            gs: Vec::new(),
            mp: Vec::new(),
            local: Vec::new(),
            binom: Vec::new(),
            m2l_list: Vec::new(),
            p2p_list: Vec::new(),
            down: Vec::new(),
            stacks: Vec::new(),
            us: Vec::new(),
            vs: Vec::new(),
        }
    }

    /// The parameters.
    pub fn params(&self) -> &FmmParams {
        &self.params
    }

    /// Expansion order used for the current tolerance: the M2L + L2P bound
    /// `2 theta^p / (1 - theta) <= tol / 2`.
    pub fn order(&self) -> usize {
        order_for(0.5 * self.params.tolerance, self.theta, 2.0)
    }

    /// Separation parameter in use (default [`FMM_THETA`]).
    pub fn theta(&self) -> f64 {
        self.theta
    }

    /// Overrides the separation parameter (clamped to `[0.2, 0.9]`), for
    /// tuning; the order follows from the tolerance as before.
    pub fn set_theta(&mut self, theta: f64) {
        self.theta = if theta.is_nan() {
            FMM_THETA
        } else {
            theta.clamp(0.2, 0.9)
        };
    }

    /// The tree of the last evaluation.
    pub fn tree(&self) -> &QuadTree {
        &self.tree
    }

    /// Velocity `(u, v)` induced at every particle by all particles
    /// `(x, y, gamma)` (targets = sources), overwriting `u` and `v`.
    /// Cost O(N) for a fixed tolerance and bounded clustering (tree build
    /// O(N log N)).
    pub fn evaluate(
        &mut self,
        x: &[f64],
        y: &[f64],
        gamma: &[f64],
        u: &mut [f64],
        v: &mut [f64],
    ) -> Result<Diagnostics, FastSumError> {
        validate(&self.params, x, y, gamma, u, v)?;
        let n = x.len();
        let p = self.order();
        let mut diag = Diagnostics {
            n,
            order: p,
            theta: self.theta,
            ..Default::default()
        };
        if n == 0 {
            return Ok(diag);
        }
        let tol = self.params.tolerance.clamp(MIN_TOLERANCE, 0.1);
        let r_reg = regularisation_radius(self.params.sigma, 0.5 * tol);
        let inv2s2 = 1.0 / (2.0 * self.params.sigma * self.params.sigma);

        // Plan: tree, sorted circulations, interaction lists.
        self.tree.build(x, y, self.params.leaf_size);
        let tree = &self.tree;
        let nn = tree.nodes.len();
        self.gs.resize(n, 0.0);
        self.gs
            .par_iter_mut()
            .zip(&tree.perm)
            .for_each(|(g, &j)| *g = gamma[j as usize]);
        binomial_table(p, &mut self.binom);
        self.build_lists(r_reg, self.theta);

        // Execute.
        let tree = &self.tree;
        let nodes = &tree.nodes;
        self.mp.clear();
        self.mp.resize(nn * p, C64::default());
        upward_pass(tree, &self.gs, p, &mut self.mp);

        // M2L: every box independently. Cost O(p^2) per list entry.
        self.local.clear();
        self.local.resize(nn * p, C64::default());
        let mp = &self.mp;
        let binom = &self.binom;
        let lists = &self.m2l_list;
        self.local
            .par_chunks_mut(p)
            .enumerate()
            .for_each(|(a, out)| {
                let na = &nodes[a];
                for &b in &lists[a] {
                    let nb = &nodes[b as usize];
                    let off = b as usize * p;
                    m2l(
                        &mp[off..off + p],
                        nb.half,
                        na.cx - nb.cx,
                        na.cy - nb.cy,
                        na.half,
                        binom,
                        out,
                    );
                }
            });

        // L2L downward by level. Cost O(p^2) per box.
        let nl = tree.level_start.len() - 1;
        for l in 1..nl {
            let (ls, le) = (tree.level_start[l], tree.level_start[l + 1]);
            let (lo, hi) = self.local.split_at_mut(ls * p);
            let lo: &[C64] = lo;
            hi[..(le - ls) * p]
                .par_chunks_mut(p)
                .enumerate()
                .for_each(|(k, out)| {
                    let nd = &nodes[ls + k];
                    let pa = &nodes[nd.parent as usize];
                    let off = nd.parent as usize * p;
                    l2l(
                        &lo[off..off + p],
                        nd.cx - pa.cx,
                        nd.cy - pa.cy,
                        pa.half,
                        nd.half,
                        out,
                    );
                });
        }

        // L2P + P2P at leaves. Cost O(p) per particle + the near pairs.
        self.us.resize(n, 0.0);
        self.vs.resize(n, 0.0);
        let (xs, ys, gs) = (&tree.xs, &tree.ys, &self.gs);
        let local = &self.local;
        let p2p_list = &self.p2p_list;
        let c = 1.0 / (2.0 * PI);
        for_each_leaf(tree, &mut self.us, &mut self.vs, &|node_id, nd, ub, vb| {
            let a = (nd.start as usize, nd.end as usize);
            let loc = &local[node_id * p..node_id * p + p];
            for (k, (ui, vi)) in ub.iter_mut().zip(vb.iter_mut()).enumerate() {
                let f = l2p(loc, nd.cx, nd.cy, nd.half, xs[a.0 + k], ys[a.0 + k]);
                *ui = f.im * c;
                *vi = f.re * c;
            }
            for &b in &p2p_list[node_id] {
                p2p_boxes(nd, &nodes[b as usize], xs, ys, gs, inv2s2, ub, vb);
            }
        });
        unsort(&tree.perm, &self.us, &self.vs, u, v);

        diag.depth = tree.depth();
        diag.leaves = tree.leaves.len();
        diag.nodes = nn;
        diag.far_interactions = self.m2l_list.iter().map(Vec::len).sum();
        diag.near_pairs = tree
            .leaves
            .iter()
            .map(|&a| {
                let na = nodes[a as usize].len();
                self.p2p_list[a as usize]
                    .iter()
                    .map(|&b| na * nodes[b as usize].len())
                    .sum::<usize>()
            })
            .sum();
        Ok(diag)
    }

    /// Dual-tree traversal, top down by level: box A examines the candidate
    /// sources handed down by its parent, accepting well-separated ones for
    /// M2L, pairing leaves for P2P, opening larger sources and handing the
    /// rest to its children. Cost O(list length) per box, parallel per level.
    fn build_lists(&mut self, r_reg: f64, theta: f64) {
        let tree = &self.tree;
        let nodes = &tree.nodes;
        let nn = nodes.len();
        for lst in [&mut self.m2l_list, &mut self.p2p_list, &mut self.down] {
            lst.resize_with(nn, Vec::new);
            for l in lst.iter_mut() {
                l.clear();
            }
        }
        let nl = tree.level_start.len() - 1;
        // Work stacks, one per box of the widest level, reused (capacity
        // kept between levels and calls: no allocation once warm).
        let width = (0..nl)
            .map(|l| tree.level_start[l + 1] - tree.level_start[l])
            .max()
            .unwrap_or(0);
        if self.stacks.len() < width {
            self.stacks.resize_with(width, Vec::new);
        }
        for l in 0..nl {
            let (ls, le) = (tree.level_start[l], tree.level_start[l + 1]);
            let (prev, cur) = self.down.split_at_mut(ls);
            let prev: &[Vec<u32>] = prev;
            self.m2l_list[ls..le]
                .par_iter_mut()
                .zip(self.p2p_list[ls..le].par_iter_mut())
                .zip(cur[..le - ls].par_iter_mut())
                .zip(self.stacks[..le - ls].par_iter_mut())
                .enumerate()
                .for_each(|(k, (((m2l, p2p), down), stack))| {
                    let a = ls + k;
                    let na = &nodes[a];
                    stack.clear();
                    if a == 0 {
                        stack.push(0);
                    } else {
                        stack.extend_from_slice(&prev[na.parent as usize]);
                    }
                    while let Some(b) = stack.pop() {
                        if b as usize == a {
                            if na.is_leaf() {
                                p2p.push(b);
                            } else {
                                down.push(b);
                            }
                            continue;
                        }
                        let nb = &nodes[b as usize];
                        let d = (na.cx - nb.cx).hypot(na.cy - nb.cy);
                        let rs = na.radius + nb.radius;
                        if na.radius.max(nb.radius) <= theta * (d - na.radius.min(nb.radius))
                            && d - rs >= r_reg
                        {
                            m2l.push(b);
                        } else if na.is_leaf() && nb.is_leaf() {
                            p2p.push(b);
                        } else if !nb.is_leaf() && (na.is_leaf() || nb.level <= na.level) {
                            stack.extend(nb.children().map(|c| c as u32));
                        } else {
                            down.push(b);
                        }
                    }
                });
        }
    }
}

/// Seeded point sets and direct-sum comparisons shared by the tests.
#[cfg(test)]
pub(crate) mod testutil {
    use crate::core::biot_savart::{biot_savart_2d, Blobs};
    use crate::core::rng::SplitMix64;

    /// Point distributions of the tests.
    #[derive(Clone, Copy, Debug)]
    pub(crate) enum Dist {
        /// Uniform in the unit square, circulations uniform in [-1, 1].
        Uniform,
        /// Five Gaussian clusters of very different widths, positive circulations.
        Clusters,
    }

    /// `n` seeded particles `(x, y, gamma)`.
    pub(crate) fn points(n: usize, dist: Dist, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut r = SplitMix64::new(seed);
        let mut x = Vec::with_capacity(n);
        let mut y = Vec::with_capacity(n);
        let mut g = Vec::with_capacity(n);
        let centres = [
            (0.2, 0.3, 0.05),
            (0.7, 0.6, 0.01),
            (0.4, 0.8, 0.002),
            (0.85, 0.15, 0.1),
            (0.5, 0.5, 0.0005),
        ];
        for i in 0..n {
            match dist {
                Dist::Uniform => {
                    x.push(r.uniform(0.0, 1.0));
                    y.push(r.uniform(0.0, 1.0));
                    g.push(r.uniform(-1.0, 1.0));
                }
                Dist::Clusters => {
                    let (cx, cy, w) = centres[i % centres.len()];
                    x.push(cx + w * r.normal());
                    y.push(cy + w * r.normal());
                    g.push(r.uniform(0.1, 1.0));
                }
            }
        }
        (x, y, g)
    }

    /// Relative L2 and max-norm (relative to max |u|) errors of `(u, v)`
    /// against the direct sum, on `m` evenly spread targets (all if `m >= n`).
    pub(crate) fn errors(
        x: &[f64],
        y: &[f64],
        g: &[f64],
        sigma: f64,
        u: &[f64],
        v: &[f64],
        m: usize,
    ) -> (f64, f64) {
        let n = x.len();
        let idx: Vec<usize> = if m >= n {
            (0..n).collect()
        } else {
            let mut r = SplitMix64::new(99);
            (0..m).map(|_| (r.next_u64() % n as u64) as usize).collect()
        };
        let tx: Vec<f64> = idx.iter().map(|&i| x[i]).collect();
        let ty: Vec<f64> = idx.iter().map(|&i| y[i]).collect();
        let mut ud = vec![0.0; idx.len()];
        let mut vd = vec![0.0; idx.len()];
        let src = Blobs {
            x,
            y,
            gamma: g,
            sigma,
        };
        biot_savart_2d(&src, &tx, &ty, &mut ud, &mut vd);
        let (mut num, mut den, mut emax, mut umax) = (0.0, 0.0, 0.0f64, 0.0f64);
        for (k, &i) in idx.iter().enumerate() {
            let e2 = (u[i] - ud[k]).powi(2) + (v[i] - vd[k]).powi(2);
            let m2 = ud[k] * ud[k] + vd[k] * vd[k];
            num += e2;
            den += m2;
            emax = emax.max(e2.sqrt());
            umax = umax.max(m2.sqrt());
        }
        if den == 0.0 {
            return (num.sqrt(), emax);
        }
        ((num / den).sqrt(), emax / umax)
    }
}

#[cfg(test)]
mod tests {
    use super::testutil::{errors, points, Dist};
    use super::*;
    use crate::core::biot_savart::{biot_savart_2d, Blobs};
    use crate::core::rng::SplitMix64;

    /// Singular Cauchy sum `sum g / (z - z_q)` at `(x, y)`.
    fn cauchy(xs: &[f64], ys: &[f64], gs: &[f64], x: f64, y: f64) -> C64 {
        let mut f = C64::default();
        for i in 0..xs.len() {
            f = f.add(C64::new(x - xs[i], y - ys[i]).inv().scale(gs[i]));
        }
        f
    }

    fn cluster(n: usize, cx: f64, cy: f64, h: f64, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut r = SplitMix64::new(seed);
        let x = (0..n).map(|_| cx + r.uniform(-h, h)).collect();
        let y = (0..n).map(|_| cy + r.uniform(-h, h)).collect();
        let g = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        (x, y, g)
    }

    fn abs_sum(g: &[f64]) -> f64 {
        g.iter().map(|a| a.abs()).sum()
    }

    fn cabs(z: C64) -> f64 {
        z.re.hypot(z.im)
    }

    #[test]
    fn p2m_m2p_meets_the_predicted_error() {
        let h = 0.5;
        let (x, y, g) = cluster(60, 0.1, -0.2, h, 1);
        let rho = x
            .iter()
            .zip(&y)
            .map(|(a, b)| (a - 0.1).hypot(b + 0.2))
            .fold(0.0, f64::max);
        for &p in &[5usize, 10, 20, 40] {
            let mut mp = vec![C64::default(); p];
            p2m(&x, &y, &g, 0.1, -0.2, h, &mut mp);
            for &(tx, ty) in &[(2.0, 0.3), (-1.5, -2.0), (0.1, 1.9)] {
                let d = (tx - 0.1f64).hypot(ty + 0.2);
                let r = rho / d;
                let bound = abs_sum(&g) * r.powi(p as i32) / (d * (1.0 - r));
                let err = cabs(
                    m2p(&mp, 0.1, -0.2, h, tx, ty).add(cauchy(&x, &y, &g, tx, ty).scale(-1.0)),
                );
                assert!(
                    err <= bound * (1.0 + 1e-9) + 1e-14,
                    "p {p}: {err:e} > {bound:e}"
                );
                // The bound is not vacuous: the error decays with p.
                if p >= 20 {
                    assert!(err < 1e-5 * abs_sum(&g) / d);
                }
            }
        }
    }

    #[test]
    fn m2m_equals_direct_p2m_about_the_parent() {
        let p = 30;
        let mut parent = vec![C64::default(); p];
        let mut direct = vec![C64::default(); p];
        let (mut ax, mut ay, mut ag) = (vec![], vec![], vec![]);
        for (k, &(cx, cy)) in [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)]
            .iter()
            .enumerate()
        {
            let (x, y, g) = cluster(30, cx, cy, 0.5, 10 + k as u64);
            let mut ch = vec![C64::default(); p];
            p2m(&x, &y, &g, cx, cy, 0.5, &mut ch);
            m2m(&ch, cx, cy, 0.5, 1.0, &mut parent);
            ax.extend(x);
            ay.extend(y);
            ag.extend(g);
        }
        p2m(&ax, &ay, &ag, 0.0, 0.0, 1.0, &mut direct);
        for k in 0..p {
            let e = cabs(parent[k].add(direct[k].scale(-1.0)));
            assert!(e <= 1e-13 * abs_sum(&ag), "term {k}: {e:e}");
        }
    }

    #[test]
    fn m2l_and_l2p_meet_the_predicted_error() {
        // Source box B at the origin (half side 0.5), target box A at distance.
        let (x, y, g) = cluster(80, 0.0, 0.0, 0.5, 3);
        let rho_b = x
            .iter()
            .zip(&y)
            .map(|(a, b)| a.hypot(*b))
            .fold(0.0, f64::max);
        let (ca, ha): ((f64, f64), f64) = ((2.5, 1.5), 0.5);
        let rho_a = 0.5f64.hypot(0.5);
        let d = ca.0.hypot(ca.1);
        let theta = (rho_a + rho_b) / d;
        let mut r = SplitMix64::new(8);
        for &p in &[4usize, 8, 16, 32] {
            let mut binom = Vec::new();
            binomial_table(p, &mut binom);
            let mut mp = vec![C64::default(); p];
            p2m(&x, &y, &g, 0.0, 0.0, 0.5, &mut mp);
            let mut loc = vec![C64::default(); p];
            m2l(&mp, 0.5, ca.0, ca.1, ha, &binom, &mut loc);
            let bound = abs_sum(&g) * theta.powi(p as i32) / (d * (1.0 - theta));
            for _ in 0..20 {
                let tx = ca.0 + r.uniform(-ha, ha);
                let ty = ca.1 + r.uniform(-ha, ha);
                let err = cabs(
                    l2p(&loc, ca.0, ca.1, ha, tx, ty).add(cauchy(&x, &y, &g, tx, ty).scale(-1.0)),
                );
                assert!(err <= bound, "p {p}: {err:e} > {bound:e}");
            }
        }
    }

    #[test]
    fn l2l_is_an_exact_shift() {
        let p = 25;
        let mut binom = Vec::new();
        binomial_table(p, &mut binom);
        let (x, y, g) = cluster(40, 0.0, 0.0, 0.5, 4);
        let mut mp = vec![C64::default(); p];
        p2m(&x, &y, &g, 0.0, 0.0, 0.5, &mut mp);
        let mut loc = vec![C64::default(); p];
        m2l(&mp, 0.5, 4.0, 0.0, 1.0, &binom, &mut loc);
        let mut r = SplitMix64::new(2);
        for &(dx, dy) in &[(-0.5, -0.5), (0.5, 0.5), (0.5, -0.5)] {
            let mut child = vec![C64::default(); p];
            l2l(&loc, dx, dy, 1.0, 0.5, &mut child);
            for _ in 0..10 {
                let tx = 4.0 + dx + r.uniform(-0.5, 0.5);
                let ty = dy + r.uniform(-0.5, 0.5);
                let a = l2p(&loc, 4.0, 0.0, 1.0, tx, ty);
                let b = l2p(&child, 4.0 + dx, dy, 0.5, tx, ty);
                assert!(cabs(a.add(b.scale(-1.0))) <= 1e-14 * abs_sum(&g));
            }
        }
    }

    #[test]
    fn p2p_matches_the_reference_blob_kernel() {
        let (x, y, g) = cluster(200, 0.0, 0.0, 0.3, 5);
        let (tx, ty, _) = cluster(100, 0.1, 0.0, 0.3, 6);
        let sigma = 0.05;
        let mut u = vec![0.0; 100];
        let mut v = vec![0.0; 100];
        p2p(
            &x,
            &y,
            &g,
            &tx,
            &ty,
            1.0 / (2.0 * sigma * sigma),
            &mut u,
            &mut v,
        );
        let mut ur = vec![0.0; 100];
        let mut vr = vec![0.0; 100];
        biot_savart_2d(
            &Blobs {
                x: &x,
                y: &y,
                gamma: &g,
                sigma,
            },
            &tx,
            &ty,
            &mut ur,
            &mut vr,
        );
        for k in 0..100 {
            assert!((u[k] - ur[k]).abs() <= 1e-13 * ur[k].abs().max(1.0));
            assert!((v[k] - vr[k]).abs() <= 1e-13 * vr[k].abs().max(1.0));
        }
        // Self term vanishes.
        let (mut a, mut b) = ([0.0], [0.0]);
        p2p(&[0.3], &[0.2], &[1.0], &[0.3], &[0.2], 10.0, &mut a, &mut b);
        assert_eq!((a[0], b[0]), (0.0, 0.0));
    }

    #[test]
    fn order_follows_the_bound() {
        for &tol in &[1e-3, 1e-6, 1e-9, 1e-12] {
            let p = order_for(tol, FMM_THETA, 2.0);
            let b = 2.0 * FMM_THETA.powi(p as i32) / (1.0 - FMM_THETA);
            assert!(b <= tol && b / FMM_THETA > tol, "tol {tol:e} p {p}");
        }
        assert!(order_for(1e-30, 0.5, 1.0) <= PMAX);
    }

    fn run(
        n: usize,
        dist: Dist,
        tol: f64,
        leaf: usize,
        sigma: f64,
        m: usize,
    ) -> (f64, f64, Diagnostics) {
        let (x, y, g) = points(n, dist, 1000 + n as u64);
        let mut fmm = Fmm2d::new(FmmParams {
            tolerance: tol,
            leaf_size: leaf,
            sigma,
        });
        let mut u = vec![0.0; n];
        let mut v = vec![0.0; n];
        let d = fmm
            .evaluate(&x, &y, &g, &mut u, &mut v)
            .expect("valid input");
        let (l2, linf) = errors(&x, &y, &g, sigma, &u, &v, m);
        eprintln!(
            "fmm {dist:?} n={n} tol={tol:e} sigma={sigma:e}: L2 {l2:.2e} max {linf:.2e} (p={} depth={} leaves={} m2l={} near={})",
            d.order, d.depth, d.leaves, d.far_interactions, d.near_pairs
        );
        (l2, linf, d)
    }

    #[test]
    fn tolerance_is_kept_uniform_and_clustered() {
        for &tol in &[1e-3, 1e-6, 1e-9, 1e-12] {
            for &dist in &[Dist::Uniform, Dist::Clusters] {
                for &(n, m) in &[(2_000usize, 2_000usize), (100_000, 1_000)] {
                    // sigma = spacing for uniform points; the clusters are far
                    // denser, sigma = 0.1 / sqrt(N) (the cores of the narrowest
                    // clusters are still regularised, widening the near field).
                    let sigma = match dist {
                        Dist::Uniform => 1.0 / (n as f64).sqrt(),
                        Dist::Clusters => 0.1 / (n as f64).sqrt(),
                    };
                    let (l2, linf, d) = run(n, dist, tol, 48, sigma, m);
                    assert!(
                        l2 <= tol && linf <= tol,
                        "{dist:?} n {n} tol {tol:e}: {l2:e} {linf:e}"
                    );
                    if n == 100_000 {
                        assert!(d.far_interactions > 0 && d.depth >= 4);
                    }
                }
            }
        }
    }

    #[test]
    fn large_sigma_widens_the_near_field() {
        // sigma comparable to the domain: most of the sum is regularised.
        for &tol in &[1e-6, 1e-12] {
            let (l2, linf, d) = run(5_000, Dist::Uniform, tol, 32, 0.05, 5_000);
            assert!(l2 <= tol && linf <= tol);
            let (_, _, d0) = run(5_000, Dist::Uniform, tol, 32, 1e-4, 10);
            assert!(d.near_pairs > d0.near_pairs);
        }
    }

    #[test]
    fn edge_cases() {
        let params = FmmParams {
            tolerance: 1e-9,
            leaf_size: 8,
            sigma: 0.01,
        };
        let mut fmm = Fmm2d::new(params);
        // N = 0.
        let d = fmm
            .evaluate(&[], &[], &[], &mut [], &mut [])
            .expect("empty is valid");
        assert_eq!(d.n, 0);
        // N = 1: no self-induced velocity.
        let (mut u, mut v) = ([1.0], [1.0]);
        fmm.evaluate(&[0.3], &[0.7], &[2.0], &mut u, &mut v)
            .expect("valid");
        assert_eq!((u[0], v[0]), (0.0, 0.0));
        // N = 2 and coincident pairs.
        let check = |fmm: &mut Fmm2d, x: &[f64], y: &[f64], g: &[f64], tol: f64| {
            let n = x.len();
            let mut u = vec![0.0; n];
            let mut v = vec![0.0; n];
            fmm.evaluate(x, y, g, &mut u, &mut v).expect("valid");
            assert!(u.iter().chain(&v).all(|a| a.is_finite()));
            let (l2, linf) = errors(x, y, g, fmm.params().sigma, &u, &v, n);
            assert!(l2 <= tol && linf <= tol, "{l2:e} {linf:e}");
        };
        check(&mut fmm, &[0.0, 1.0], &[0.0, 0.5], &[1.0, -2.0], 1e-13);
        check(&mut fmm, &[0.2, 0.2], &[0.1, 0.1], &[1.0, 3.0], 1e-13);
        // Coincident particles (300 at one point) among uniform ones.
        let (mut x, mut y, mut g) = points(3_000, Dist::Uniform, 7);
        for k in 0..300 {
            x[k] = 0.25;
            y[k] = 0.75;
            g[k] = 0.5;
        }
        check(&mut fmm, &x, &y, &g, 1e-9);
        // All particles coincident.
        check(&mut fmm, &[0.5; 50], &[0.5; 50], &[1.0; 50], 1e-13);
        // All particles in one leaf: pure direct sum.
        let (x, y, g) = points(500, Dist::Clusters, 8);
        let mut one = Fmm2d::new(FmmParams {
            leaf_size: 1000,
            ..params
        });
        check(&mut one, &x, &y, &g, 1e-13);
        // Particles exactly on box boundaries (a lattice with the root's mid
        // lines and quarter lines among its rows and columns).
        let mut x = Vec::new();
        let mut y = Vec::new();
        for i in 0..=64 {
            for j in 0..=64 {
                x.push(i as f64 / 64.0);
                y.push(j as f64 / 64.0);
            }
        }
        let g: Vec<f64> = (0..x.len())
            .map(|k| ((k * 7919) % 13) as f64 - 6.0)
            .collect();
        check(&mut fmm, &x, &y, &g, 1e-9);
    }

    #[test]
    fn invalid_input_is_an_error_not_a_panic() {
        let mut fmm = Fmm2d::new(FmmParams::default());
        let (mut u, mut v) = ([0.0; 2], [0.0; 2]);
        assert_eq!(
            fmm.evaluate(&[0.0], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v),
            Err(FastSumError::LengthMismatch)
        );
        assert_eq!(
            fmm.evaluate(&[0.0, f64::NAN], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v),
            Err(FastSumError::NonFinite)
        );
        let mut bad = Fmm2d::new(FmmParams {
            sigma: 0.0,
            ..FmmParams::default()
        });
        assert!(matches!(
            bad.evaluate(&[0.0, 1.0], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v),
            Err(FastSumError::InvalidParams(_))
        ));
        let mut bad = Fmm2d::new(FmmParams {
            sigma: 1e-200,
            ..FmmParams::default()
        });
        assert!(bad
            .evaluate(&[0.0, 1.0], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v)
            .is_err());
        let mut bad = Fmm2d::new(FmmParams {
            leaf_size: 0,
            ..FmmParams::default()
        });
        assert!(bad
            .evaluate(&[0.0, 1.0], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v)
            .is_err());
        let mut bad = Fmm2d::new(FmmParams {
            tolerance: -1.0,
            ..FmmParams::default()
        });
        assert!(bad
            .evaluate(&[0.0, 1.0], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v)
            .is_err());
        // Extreme but valid tolerances are clamped.
        let mut f = Fmm2d::new(FmmParams {
            tolerance: 10.0,
            ..FmmParams::default()
        });
        assert!(f
            .evaluate(&[0.0, 1.0], &[0.0, 1.0], &[1.0, 1.0], &mut u, &mut v)
            .is_ok());
    }

    #[test]
    fn repeated_evaluations_reuse_buffers_and_agree() {
        let (x, y, g) = points(20_000, Dist::Clusters, 5);
        let mut fmm = Fmm2d::new(FmmParams {
            tolerance: 1e-6,
            leaf_size: 32,
            sigma: 0.005,
        });
        let mut u1 = vec![0.0; x.len()];
        let mut v1 = vec![0.0; x.len()];
        fmm.evaluate(&x, &y, &g, &mut u1, &mut v1).expect("valid");
        let cap = (fmm.mp.capacity(), fmm.local.capacity(), fmm.us.capacity());
        let mut u2 = vec![0.0; x.len()];
        let mut v2 = vec![0.0; x.len()];
        fmm.evaluate(&x, &y, &g, &mut u2, &mut v2).expect("valid");
        assert_eq!(
            cap,
            (fmm.mp.capacity(), fmm.local.capacity(), fmm.us.capacity())
        );
        assert_eq!(u1, u2);
        assert_eq!(v1, v2);
    }
}
