//! One-sided remeshing of the interface nodes whose M4' stencil crosses a
//! medial axis of the level set (thin filaments, gaps between close
//! interfaces, corners).
//!
//! After reinitialisation `phi` is a distance, with a kink on the medial
//! axis between two interfaces. Where that axis lies within the 2 h reach
//! of M4' from an interface node, the kernel's negative outer weights mix
//! the other sheet's distance into the node and move the interface: a
//! straight strip 2.5 h wide gains about 0.7% of its width per remeshing,
//! one 1.5 h wide loses it, so filaments drift to about 3 h wide. At those
//! nodes, and only there, the remeshed value is replaced by a weighted
//! least-squares fit (quadratic, falling back to linear) to the particles
//! of the node's own sheet: those whose gradient at emission points the
//! same way as that of the particle nearest the node. A distance is smooth
//! on one sheet, so the fit is second order where M4' is biased at O(h).
//!
//! Cost: a counting sort of the particles by nearest node (one pass over
//! the particles and one over the grid), then for each interface node a
//! scan of the 5^d bins around it; the fit (6 or 10 unknowns) runs only at
//! the nodes whose stencil holds a particle of the other sheet.
use rayon::prelude::*;

/// Particles binned by nearest node, and the sheet test's results.
#[derive(Debug, Default)]
pub struct SheetFit {
    start: Vec<u32>,
    fill: Vec<u32>,
    items: Vec<u32>,
    fixes: Vec<(usize, f64)>,
}

/// Most particles one node's stencil may hold (a node with more keeps its
/// M4' value): 16 (2D) or 64 (3D) for particles on the lattice, several
/// times that under the compression one step can bring.
const MAX_NEAR: usize = 384;
/// Two particles lie on different sheets when their gradients make an
/// angle above 134 degrees (cosine below this). Chosen by the single
/// vortex's shape error: at T = 8 and h = 1/128 and 1/256, -0.5 gives
/// 1.54 h and 0.66 h, -0.7 1.50 h and 0.64 h, -0.8 1.51 h and 0.62 h, -0.9
/// 1.58 h and 0.66 h; the area change goes from a loss to a gain as the
/// cosine falls (-7.8%, -6.7%, -6.7%, -2.7% at 1/128). Zalesak's disk
/// (h = 0.01) changes its area by -0.2997% at -0.7 and -0.301% at -0.8.
const OTHER_SHEET: f64 = -0.7;
/// Gradients shorter than this have no direction (medial axis).
const MIN_GRAD: f64 = 0.2;
/// Largest change of a node's value by the refit, in cells.
const MAX_CHANGE: f64 = 0.5;

/// Inputs of one pass: the grid and the particles after the move.
pub struct Particles<'a> {
    /// Nodes per axis (`n[2] = 1` in 2D).
    pub n: [usize; 3],
    /// Coordinates of node 0.
    pub origin: [f64; 3],
    /// Node spacing.
    pub h: f64,
    /// Dimension (2 or 3).
    pub dim: usize,
    /// Positions (`pos[2]` empty in 2D).
    pub pos: [&'a [f64]; 3],
    /// Carried `phi`.
    pub phi: &'a [f64],
    /// Gradient of `phi` at emission (`grad[2]` empty in 2D).
    pub grad: [&'a [f64]; 3],
}

/// The M4 cubic B-spline (positive, support 2), the fit's weight.
fn bspline(r: f64) -> f64 {
    let r = r.abs();
    if r < 1.0 {
        2.0 / 3.0 - r * r + 0.5 * r * r * r
    } else if r < 2.0 {
        let s = 2.0 - r;
        s * s * s / 6.0
    } else {
        0.0
    }
}

/// Solves the symmetric `m x m` system `a x = b` (row-major, `m <= 10`) by
/// Gaussian elimination with partial pivoting; `None` when a pivot falls
/// below `1e-10` of the largest diagonal entry (too few points for the basis).
fn solve(a: &mut [f64; 100], b: &mut [f64; 10], m: usize) -> Option<f64> {
    let scale = (0..m).map(|i| a[i * 10 + i]).fold(0.0, f64::max);
    if scale <= 0.0 {
        return None;
    }
    for k in 0..m {
        let p = (k..m)
            .max_by(|&i, &j| a[i * 10 + k].abs().total_cmp(&a[j * 10 + k].abs()))
            .unwrap_or(k);
        if a[p * 10 + k].abs() < 1e-10 * scale {
            return None;
        }
        if p != k {
            for c in 0..m {
                a.swap(k * 10 + c, p * 10 + c);
            }
            b.swap(k, p);
        }
        for i in k + 1..m {
            let f = a[i * 10 + k] / a[k * 10 + k];
            for c in k..m {
                a[i * 10 + c] -= f * a[k * 10 + c];
            }
            b[i] -= f * b[k];
        }
    }
    for k in (0..m).rev() {
        let mut s = b[k];
        for c in k + 1..m {
            s -= a[k * 10 + c] * b[c];
        }
        b[k] = s / a[k * 10 + k];
    }
    Some(b[0])
}

/// Basis of the fit at offset `q` (in cells): 1, the coordinates, then the
/// quadratic monomials; returns the number of terms for `quadratic`.
fn basis(q: [f64; 3], dim: usize, quadratic: bool, out: &mut [f64; 10]) -> usize {
    out[0] = 1.0;
    out[1] = q[0];
    out[2] = q[1];
    if dim == 2 {
        if !quadratic {
            return 3;
        }
        out[3] = q[0] * q[0];
        out[4] = q[0] * q[1];
        out[5] = q[1] * q[1];
        6
    } else {
        out[3] = q[2];
        if !quadratic {
            return 4;
        }
        out[4] = q[0] * q[0];
        out[5] = q[1] * q[1];
        out[6] = q[2] * q[2];
        out[7] = q[0] * q[1];
        out[8] = q[0] * q[2];
        out[9] = q[1] * q[2];
        10
    }
}

impl SheetFit {
    /// An empty pass (buffers grow on first use).
    pub fn new() -> Self {
        Self::default()
    }

    /// Replaces the remeshed `phi` at the interface nodes whose stencil
    /// crosses a medial axis; `supported(i)` says whether node `i` had
    /// full M4' support. Returns the number of nodes refitted.
    pub fn apply(
        &mut self,
        p: &Particles<'_>,
        phi: &mut [f64],
        supported: impl Fn(usize) -> bool + Sync,
    ) -> usize {
        let n = p.n;
        let len = n[0] * n[1] * n[2];
        let np = p.phi.len();
        let inv_h = 1.0 / p.h;
        let node_of = |k: usize| -> usize {
            let mut idx = 0;
            let mut stride = 1;
            for (a, &na) in n.iter().enumerate().take(p.dim) {
                let c = ((p.pos[a][k] - p.origin[a]) * inv_h).round();
                let c = c.clamp(0.0, (na - 1) as f64) as usize;
                idx += c * stride;
                stride *= na;
            }
            idx
        };
        // Counting sort of the particles by nearest node.
        self.start.clear();
        self.start.resize(len + 1, 0);
        for k in 0..np {
            self.start[node_of(k) + 1] += 1;
        }
        for i in 0..len {
            self.start[i + 1] += self.start[i];
        }
        self.items.resize(np, 0);
        self.fill.clear();
        self.fill.extend_from_slice(&self.start[..len]);
        for k in 0..np {
            let c = node_of(k);
            self.items[self.fill[c] as usize] = k as u32;
            self.fill[c] += 1;
        }
        let strides = [1, n[0], n[0] * n[1]];
        let (start, items) = (&self.start, &self.items);
        let phi_ro: &[f64] = phi;
        self.fixes.clear();
        let fixes = (0..len)
            .into_par_iter()
            .filter(|&i| {
                supported(i)
                    && (0..p.dim).any(|a| {
                        let c = (i / strides[a]) % n[a];
                        (c + 1 < n[a] && phi_ro[i] * phi_ro[i + strides[a]] <= 0.0)
                            || (c > 0 && phi_ro[i] * phi_ro[i - strides[a]] <= 0.0)
                    })
            })
            .filter_map(|i| {
                let c = [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])];
                let x = [
                    p.origin[0] + c[0] as f64 * p.h,
                    p.origin[1] + c[1] as f64 * p.h,
                    p.origin[2] + c[2] as f64 * p.h,
                ];
                let lo = |a: usize| if a < p.dim { c[a].saturating_sub(2) } else { 0 };
                let hi = |a: usize| {
                    if a < p.dim {
                        (c[a] + 2).min(n[a] - 1)
                    } else {
                        0
                    }
                };
                // Particles within the M4' reach, as offsets in cells.
                let mut near = [[0.0f64; 3]; MAX_NEAR];
                let mut ids = [0u32; MAX_NEAR];
                let mut len_near = 0;
                for cz in lo(2)..=hi(2) {
                    for cy in lo(1)..=hi(1) {
                        for cx in lo(0)..=hi(0) {
                            let b = cx + n[0] * (cy + n[1] * cz);
                            for &k in &items[start[b] as usize..start[b + 1] as usize] {
                                let k = k as usize;
                                let mut q = [0.0; 3];
                                let mut inside = true;
                                for a in 0..p.dim {
                                    q[a] = (p.pos[a][k] - x[a]) * inv_h;
                                    inside &= q[a].abs() < 2.0;
                                }
                                if inside {
                                    if len_near == MAX_NEAR {
                                        return None;
                                    }
                                    near[len_near] = q;
                                    ids[len_near] = k as u32;
                                    len_near += 1;
                                }
                            }
                        }
                    }
                }
                // The node's sheet is that of the particle nearest to it. A
                // particle is on the other sheet when its emission gradient
                // makes an angle above 134 degrees with that one's; one too
                // short to have a direction (on a medial axis, where its
                // value is right for both sheets) is on neither.
                let r2 = |q: &[f64; 3]| q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
                let (near, ids) = (&near[..len_near], &ids[..len_near]);
                let nearest =
                    (0..len_near).min_by(|&u, &v| r2(&near[u]).total_cmp(&r2(&near[v])))?;
                let r = ids[nearest] as usize;
                let g: [f64; 3] =
                    std::array::from_fn(|ax| if ax < p.dim { p.grad[ax][r] } else { 0.0 });
                let g2: f64 = g.iter().map(|v| v * v).sum();
                if g2 < MIN_GRAD * MIN_GRAD {
                    return None;
                }
                let cosine = |k: usize| -> Option<f64> {
                    let (mut d, mut gk) = (0.0, 0.0);
                    for (ax, &ga) in g.iter().enumerate().take(p.dim) {
                        d += p.grad[ax][k] * ga;
                        gk += p.grad[ax][k] * p.grad[ax][k];
                    }
                    (gk >= MIN_GRAD * MIN_GRAD).then(|| d / (gk * g2).sqrt())
                };
                let other = |k: usize| cosine(k).is_some_and(|c| c < OTHER_SHEET);
                let crosses = ids.iter().any(|&k| other(k as usize));
                if !crosses {
                    return None;
                }
                for quadratic in [true, false] {
                    let mut a = [0.0; 100];
                    let mut rhs = [0.0; 10];
                    let mut q = [0.0; 10];
                    let mut m = 0;
                    for (u, &k) in ids.iter().enumerate() {
                        let k = k as usize;
                        if other(k) {
                            continue;
                        }
                        let w: f64 = (0..p.dim).map(|ax| bspline(near[u][ax])).product();
                        if w <= 0.0 {
                            continue;
                        }
                        m = basis(near[u], p.dim, quadratic, &mut q);
                        for s in 0..m {
                            rhs[s] += w * q[s] * p.phi[k];
                            for t in 0..m {
                                a[s * 10 + t] += w * q[s] * q[t];
                            }
                        }
                    }
                    if m == 0 {
                        return None;
                    }
                    if let Some(v) = solve(&mut a, &mut rhs, m) {
                        // The M4' bias is a fraction of a cell: a larger
                        // change is an ill-posed fit, not a correction.
                        return ((v - phi_ro[i]).abs() <= MAX_CHANGE * p.h).then_some((i, v));
                    }
                }
                None
            });
        self.fixes.par_extend(fixes);
        for &(i, v) in &self.fixes {
            phi[i] = v;
        }
        self.fixes.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A quadratic is reproduced exactly by the fit, from scattered points.
    #[test]
    fn the_fit_reproduces_quadratics() {
        let f =
            |q: [f64; 3]| 0.3 - 0.7 * q[0] + 0.2 * q[1] + 0.05 * q[0] * q[0] - 0.1 * q[0] * q[1];
        let mut a = [0.0; 100];
        let mut b = [0.0; 10];
        let mut basis_v = [0.0; 10];
        let mut m = 0;
        let mut s = 12345u64;
        for _ in 0..20 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = ((s >> 11) as f64 / (1u64 << 53) as f64) * 3.8 - 1.9;
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let y = ((s >> 11) as f64 / (1u64 << 53) as f64) * 3.8 - 1.9;
            let q = [x, y, 0.0];
            let w = bspline(x) * bspline(y);
            m = basis(q, 2, true, &mut basis_v);
            for i in 0..m {
                b[i] += w * basis_v[i] * f(q);
                for j in 0..m {
                    a[i * 10 + j] += w * basis_v[i] * basis_v[j];
                }
            }
        }
        let v = solve(&mut a, &mut b, m).unwrap();
        assert!((v - 0.3).abs() < 1e-12, "fit at the node {v}");
    }
}
