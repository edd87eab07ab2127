//! Barnes-Hut style treecode (Barnes & Hut 1986, grouped targets as in
//! Barnes 1990) with complex multipole expansions, for the same vortex-blob
//! sum as [`crate::core::fmm2d`].
//!
//! For every target leaf A the source tree is walked from the root; a source
//! box B is accepted when `rho_B <= theta (d - rho_A)` (every target of A
//! sees B under the opening ratio `theta`) and the regularisation is
//! negligible, `exp(-(d - rho_A - rho_B)^2 / (2 sigma^2)) <= tol / 2`;
//! its multipole is then evaluated at each target of A (M2P). Otherwise B
//! is opened, and leaf pairs are summed directly with the blob kernel.
//!
//! Error bound: an accepted box misses `sum_q |Gamma_q| theta^p / ((d - rho_A)
//! (1 - theta))` of the Cauchy sum, so `p` is the smallest order with
//! `theta^p / (1 - theta) <= tol / 2`; `theta` is chosen from the tolerance
//! to minimise the estimated work `p / theta^2` over `[0.3, 0.8]`.
//!
//! Cost O(N log N p): P2M/M2M as in the FMM, then per target O(p) per
//! accepted box (O(log N / theta^2) boxes) plus its near field.

use crate::core::fmm2d::{
    for_each_leaf, m2p, order_for, p2p_boxes, regularisation_radius, unsort, upward_pass, validate,
    Diagnostics, FastSumError, FmmParams, C64, MIN_TOLERANCE, PMAX,
};
use crate::core::quadtree::{QuadTree, MAX_LEVEL};
use rayon::prelude::*;
use std::f64::consts::PI;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Parameters of the treecode (same fields as the FMM's).
pub type TreecodeParams = FmmParams;

/// Opening angle and order `(theta, p)` chosen for a tolerance.
pub fn treecode_theta_order(tolerance: f64) -> (f64, usize) {
    let eps = 0.5 * tolerance.clamp(MIN_TOLERANCE, 0.1);
    let mut best = (0.5, order_for(eps, 0.5, 1.0));
    let mut best_cost = f64::INFINITY;
    for i in 0..=10 {
        let theta = 0.3 + 0.05 * i as f64;
        // Unclamped order: only orders within PMAX keep the bound.
        let p = ((eps * (1.0 - theta)).ln() / theta.ln()).ceil().max(2.0);
        if p > PMAX as f64 {
            continue;
        }
        let cost = p / (theta * theta);
        if cost < best_cost {
            best_cost = cost;
            best = (theta, p as usize);
        }
    }
    best
}

/// Treecode evaluator; holds its buffers between calls.
#[derive(Clone, Debug)]
pub struct Treecode2d {
    params: TreecodeParams,
    tree: QuadTree,
    gs: Vec<f64>,
    mp: Vec<C64>,
    us: Vec<f64>,
    vs: Vec<f64>,
}

impl Treecode2d {
    /// New evaluator with the given parameters (checked at evaluation).
    pub fn new(params: TreecodeParams) -> Self {
        Self {
            params,
            tree: QuadTree::new(),
            gs: Vec::new(),
            mp: Vec::new(),
            us: Vec::new(),
            vs: Vec::new(),
        }
    }

    /// The parameters.
    pub fn params(&self) -> &TreecodeParams {
        &self.params
    }

    /// Velocity `(u, v)` induced at every particle by all particles
    /// (targets = sources), overwriting `u` and `v`.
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
        let (theta, p) = treecode_theta_order(self.params.tolerance);
        let mut diag = Diagnostics {
            n,
            order: p,
            theta,
            ..Default::default()
        };
        if n == 0 {
            return Ok(diag);
        }
        let tol = self.params.tolerance.clamp(MIN_TOLERANCE, 0.1);
        let r_reg = regularisation_radius(self.params.sigma, 0.5 * tol);
        let inv2s2 = 1.0 / (2.0 * self.params.sigma * self.params.sigma);
        self.tree.build(x, y, self.params.leaf_size);
        let tree = &self.tree;
        let nodes = &tree.nodes;
        self.gs.resize(n, 0.0);
        self.gs
            .par_iter_mut()
            .zip(&tree.perm)
            .for_each(|(g, &j)| *g = gamma[j as usize]);
        self.mp.clear();
        self.mp.resize(nodes.len() * p, C64::default());
        upward_pass(tree, &self.gs, p, &mut self.mp);

        self.us.resize(n, 0.0);
        self.vs.resize(n, 0.0);
        let (xs, ys, gs, mp) = (&tree.xs, &tree.ys, &self.gs, &self.mp);
        let c = 1.0 / (2.0 * PI);
        let far = AtomicUsize::new(0);
        let near = AtomicUsize::new(0);
        // Per target leaf: walk the source tree with a fixed stack (depth-first
        // stack holds at most 3 * depth + 1 boxes). Allocation free.
        for_each_leaf(tree, &mut self.us, &mut self.vs, &|_, na, ub, vb| {
            let (a0, a1) = (na.start as usize, na.end as usize);
            ub.fill(0.0);
            vb.fill(0.0);
            let (mut nfar, mut nnear) = (0usize, 0usize);
            let mut stack = [0u32; 4 * MAX_LEVEL as usize + 8];
            let mut top = 1usize;
            while top > 0 {
                top -= 1;
                let nb = &nodes[stack[top] as usize];
                let d = (na.cx - nb.cx).hypot(na.cy - nb.cy);
                if nb.radius <= theta * (d - na.radius) && d - na.radius - nb.radius >= r_reg {
                    let off = stack[top] as usize * p;
                    let m = &mp[off..off + p];
                    for (k, (ui, vi)) in ub.iter_mut().zip(vb.iter_mut()).enumerate() {
                        let f = m2p(m, nb.cx, nb.cy, nb.half, xs[a0 + k], ys[a0 + k]);
                        *ui += f.im * c;
                        *vi += f.re * c;
                    }
                    nfar += a1 - a0;
                } else if nb.is_leaf() {
                    nnear += (a1 - a0) * nb.len();
                    p2p_boxes(na, nb, xs, ys, gs, inv2s2, ub, vb);
                } else {
                    for ch in nb.children() {
                        stack[top] = ch as u32;
                        top += 1;
                    }
                }
            }
            far.fetch_add(nfar, Ordering::Relaxed);
            near.fetch_add(nnear, Ordering::Relaxed);
        });
        unsort(&tree.perm, &self.us, &self.vs, u, v);
        diag.depth = tree.depth();
        diag.leaves = tree.leaves.len();
        diag.nodes = nodes.len();
        diag.far_interactions = far.into_inner();
        diag.near_pairs = near.into_inner();
        Ok(diag)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::fmm2d::testutil::{errors, points, Dist};

    fn run(n: usize, dist: Dist, tol: f64, sigma: f64, m: usize) -> (f64, f64, Diagnostics) {
        let (x, y, g) = points(n, dist, 77 + n as u64);
        let mut tc = Treecode2d::new(TreecodeParams {
            tolerance: tol,
            leaf_size: 32,
            sigma,
        });
        let mut u = vec![0.0; n];
        let mut v = vec![0.0; n];
        let d = tc.evaluate(&x, &y, &g, &mut u, &mut v).expect("valid");
        let (l2, linf) = errors(&x, &y, &g, sigma, &u, &v, m);
        eprintln!(
            "treecode {dist:?} n={n} tol={tol:e}: L2 {l2:.2e} max {linf:.2e} (theta={:.2} p={} depth={} leaves={})",
            d.theta, d.order, d.depth, d.leaves
        );
        (l2, linf, d)
    }

    #[test]
    fn theta_and_order_follow_the_tolerance() {
        let mut last = 0;
        for &tol in &[1e-3, 1e-6, 1e-9, 1e-12] {
            let (theta, p) = treecode_theta_order(tol);
            assert!((0.3..=0.8).contains(&theta));
            assert!(theta.powi(p as i32) / (1.0 - theta) <= 0.5 * tol);
            assert!(p > last);
            last = p;
        }
    }

    #[test]
    fn tolerance_is_kept_uniform_and_clustered() {
        for &tol in &[1e-3, 1e-6, 1e-9, 1e-12] {
            for &dist in &[Dist::Uniform, Dist::Clusters] {
                let n = 20_000;
                let sigma = match dist {
                    Dist::Uniform => 1.0 / (n as f64).sqrt(),
                    Dist::Clusters => 0.1 / (n as f64).sqrt(),
                };
                let (l2, linf, d) = run(n, dist, tol, sigma, 1_000);
                assert!(
                    l2 <= tol && linf <= tol,
                    "{dist:?} tol {tol:e}: {l2:e} {linf:e}"
                );
                assert!(d.far_interactions > 0);
            }
        }
    }

    #[test]
    fn edge_cases() {
        let params = TreecodeParams {
            tolerance: 1e-9,
            leaf_size: 4,
            sigma: 0.01,
        };
        let mut tc = Treecode2d::new(params);
        tc.evaluate(&[], &[], &[], &mut [], &mut [])
            .expect("empty is valid");
        let (mut u, mut v) = ([1.0], [1.0]);
        tc.evaluate(&[0.3], &[0.7], &[2.0], &mut u, &mut v)
            .expect("valid");
        assert_eq!((u[0], v[0]), (0.0, 0.0));
        let mut check = |x: &[f64], y: &[f64], g: &[f64], tol: f64| {
            let n = x.len();
            let mut u = vec![0.0; n];
            let mut v = vec![0.0; n];
            tc.evaluate(x, y, g, &mut u, &mut v).expect("valid");
            let (l2, linf) = errors(x, y, g, 0.01, &u, &v, n);
            assert!(l2 <= tol && linf <= tol, "{l2:e} {linf:e}");
        };
        check(&[0.0, 1.0], &[0.0, 0.5], &[1.0, -2.0], 1e-13);
        check(&[0.5; 40], &[0.5; 40], &[1.0; 40], 1e-13);
        let (mut x, mut y, mut g) = points(2_000, Dist::Uniform, 3);
        for k in 0..100 {
            x[k] = 0.5;
            y[k] = 0.5;
            g[k] = 1.0;
        }
        check(&x, &y, &g, 1e-9);
        let mut xl = Vec::new();
        let mut yl = Vec::new();
        for i in 0..=32 {
            for j in 0..=32 {
                xl.push(i as f64 / 32.0);
                yl.push(j as f64 / 32.0);
            }
        }
        let gl: Vec<f64> = (0..xl.len()).map(|k| ((k * 31) % 7) as f64 - 3.0).collect();
        check(&xl, &yl, &gl, 1e-9);
        let mut bad = Treecode2d::new(TreecodeParams {
            sigma: -1.0,
            ..params
        });
        assert!(bad
            .evaluate(&[0.0], &[0.0], &[1.0], &mut [0.0], &mut [0.0])
            .is_err());
    }
}
