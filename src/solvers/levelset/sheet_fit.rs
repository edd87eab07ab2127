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
//! Cost: the cell list's counting sort of the particles (cells of one
//! spacing, O(N + nodes)), then for each interface node a scan of the 5^d
//! cells around it; the fit (6 or 10 unknowns) runs only at the nodes whose
//! stencil holds a particle of the other sheet.
use rayon::prelude::*;

use crate::core::neighbours::CellList;

/// The particles binned in cells of one spacing, searched two cells on
/// each side (the M4' reach), in the run's dimension.
#[derive(Debug)]
enum Cells {
    Two(CellList<2>),
    Three(CellList<3>),
}

impl Cells {
    /// Bins `pos` (`pos[2]` unused in 2D) on the grid of `p`; the list is
    /// made on the first call (a solver's grid never changes).
    fn sort(slot: &mut Option<Cells>, p: &Particles<'_>) {
        let cells = slot.get_or_insert_with(|| {
            let reach = 2.0 * p.h;
            let hi: [f64; 3] = std::array::from_fn(|a| p.origin[a] + (p.n[a] - 1) as f64 * p.h);
            // The spacing is positive and reach 2 is allowed: no error.
            const OK: &str = "a cell list over a grid of positive spacing";
            if p.dim == 2 {
                let (lo, hi) = ([p.origin[0], p.origin[1]], [hi[0], hi[1]]);
                Cells::Two(CellList::with_reach(lo, hi, reach, [false; 2], 2).expect(OK))
            } else {
                Cells::Three(CellList::with_reach(p.origin, hi, reach, [false; 3], 2).expect(OK))
            }
        });
        match cells {
            Cells::Two(c) => c.sort(p.pos[..2].try_into().expect("two axes")),
            Cells::Three(c) => c.sort(p.pos),
        }
    }

    /// Calls `f(k)` for every particle `k` in the cells within two of the
    /// cell of `x`.
    fn for_each_candidate(&self, x: [f64; 3], f: impl FnMut(usize)) {
        match self {
            Cells::Two(c) => c.for_each_candidate(&[x[0], x[1]], f),
            Cells::Three(c) => c.for_each_candidate(&x, f),
        }
    }
}

/// The particles' cell list and the refitted nodes (buffers reused).
#[derive(Debug, Default)]
pub struct SheetFit {
    cells: Option<Cells>,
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
/// (Measured with particles binned by nearest node; with the cell list, -0.7
/// gives -7.10% and 1.52 h at 1/128, the same at 1/256 and for Zalesak:
/// rounding moves the 1/128 run by about 0.4% of area.)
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
    pub pos: &'a [Vec<f64>; 3],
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
        let inv_h = 1.0 / p.h;
        Cells::sort(&mut self.cells, p);
        let cells = self.cells.as_ref().expect("sorted above");
        let strides = [1, n[0], n[0] * n[1]];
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
                // Particles within the M4' reach, as offsets in cells.
                let mut near = [[0.0f64; 3]; MAX_NEAR];
                let mut ids = [0u32; MAX_NEAR];
                let mut len_near = 0;
                let mut overflow = false;
                cells.for_each_candidate(x, |k| {
                    let mut q = [0.0; 3];
                    let mut inside = true;
                    for a in 0..p.dim {
                        q[a] = (p.pos[a][k] - x[a]) * inv_h;
                        inside &= q[a].abs() < 2.0;
                    }
                    if inside {
                        if len_near == MAX_NEAR {
                            overflow = true;
                        } else {
                            near[len_near] = q;
                            ids[len_near] = k as u32;
                            len_near += 1;
                        }
                    }
                });
                if overflow {
                    return None;
                }
                // The node's sheet is that of the particle nearest to it. A
                // particle is on the other sheet when its emission gradient
                // makes an angle above 134 degrees with that one's; one too
                // short to have a direction (on a medial axis, where its
                // value is right for both sheets) is on neither.
                let r2 = |q: &[f64; 3]| q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
                let (near, ids) = (&near[..len_near], &ids[..len_near]);
                // Ties go to the lower particle index, whatever the order
                // the cells list the candidates in.
                let nearest = (0..len_near).min_by(|&u, &v| {
                    r2(&near[u])
                        .total_cmp(&r2(&near[v]))
                        .then(ids[u].cmp(&ids[v]))
                })?;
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
