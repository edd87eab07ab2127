//! Remeshing: periodic reinitialisation of a distorted particle set onto the
//! regular lattice (Koumoutsakos et al., section 2.3.2; Koumoutsakos 1997).
//!
//! Particle weights are interpolated with M4' onto the lattice (P2M) and new
//! particles are created at the nodes whose weight is non-negligible,
//! `|W_i| > cutoff * max |W|`, so particles exist only where the field lives
//! and the set grows/shrinks with it. Because M4' conserves the moments of
//! order 0, 1 and 2, remeshing conserves total weight (circulation), linear
//! and angular impulse exactly up to round-off and the weight of the dropped
//! nodes (reported in [`RemeshStats`]). Remeshing restores the overlap
//! `h / sigma` that Lagrangian distortion destroys, which is what keeps
//! particle methods convergent in strained flows.
//!
//! New particles are emitted in lattice order (y slow, x fast), which keeps
//! the next P2M's strip sort cheap and its memory accesses sequential.
//!
//! Cost of [`Remesher2::remesh`]: one P2M (which also yields `max |W|`),
//! one pass over the nodes that counts the kept ones per row and zeroes
//! the dropped ones, and one that writes the particles (and their bounding
//! box, [`Remesher2::emitted_bounds`]).

use crate::core::grid::GridSpec2;
use crate::core::interpolation::{Boundary, P2m};
use rayon::prelude::*;

/// Outcome of one remeshing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RemeshStats {
    /// Particles created.
    pub created: usize,
    /// Sum of the weights of the nodes that were dropped by the cut-off.
    pub dropped_weight: f64,
    /// Sum of |weight| of the dropped nodes.
    pub dropped_abs_weight: f64,
    /// Largest |nodal weight|.
    pub max_abs_weight: f64,
    /// Input particles not deposited entirely (free grid too small or
    /// non-finite positions); 0 in a healthy run.
    pub incomplete: usize,
}

/// Reusable remeshing state (P2M scratch, nodal weights, row counts).
#[derive(Debug, Default)]
pub struct Remesher2 {
    p2m: P2m,
    nodal: Vec<f64>,
    /// `max |nodal|`, known from the deposit until `nodal_mut` is called.
    max_abs: Option<f64>,
    row_counts: Vec<usize>,
    /// Bounding box of the last emitted particles.
    bounds: Option<[f64; 4]>,
}

/// Output particle arrays (structure of arrays), reused between calls.
#[derive(Clone, Debug, Default)]
pub struct ParticleBuffers2 {
    /// Particle x positions.
    pub x: Vec<f64>,
    /// Particle y positions.
    pub y: Vec<f64>,
    /// Particle weights (circulation for vortex particles).
    pub w: Vec<f64>,
}

impl Remesher2 {
    /// Empty remesher; buffers grow on first use.
    pub fn new() -> Self {
        Self::default()
    }

    /// Remeshes the particles `(x, y, w)` onto `grid` and writes the new
    /// particles into `out` (cleared first; capacity is reused). `cutoff` is
    /// relative to the largest |nodal weight| (e.g. 1e-8; 0 keeps every
    /// non-zero node).
    #[allow(clippy::too_many_arguments)]
    pub fn remesh(
        &mut self,
        grid: &GridSpec2,
        bc: Boundary,
        x: &[f64],
        y: &[f64],
        w: &[f64],
        cutoff: f64,
        out: &mut ParticleBuffers2,
    ) -> RemeshStats {
        let incomplete = self.deposit(grid, bc, x, y, w);
        let mut s = self.emit(grid, cutoff, out);
        s.incomplete = incomplete;
        s
    }

    /// First half of [`Remesher2::remesh`]: P2M of the weights onto `grid`
    /// (then [`Remesher2::nodal_mut`] allows grid operations such as
    /// diffusion before [`Remesher2::emit`]). Returns the number of particles
    /// not deposited entirely.
    pub fn deposit(
        &mut self,
        grid: &GridSpec2,
        bc: Boundary,
        x: &[f64],
        y: &[f64],
        w: &[f64],
    ) -> usize {
        self.nodal.resize(grid.len(), 0.0);
        let bad = self.p2m.p2m_2d(grid, bc, x, y, w, &mut self.nodal);
        self.max_abs = Some(self.p2m.max_abs());
        bad
    }

    /// Second half of [`Remesher2::remesh`]: particles from the nodal weights.
    /// Afterwards [`Remesher2::nodal`] holds exactly the weights of the
    /// emitted particles (dropped nodes are zeroed), i.e. the P2M of the new
    /// particle set, which the next velocity evaluation can reuse instead of
    /// depositing lattice particles again.
    pub fn emit(
        &mut self,
        grid: &GridSpec2,
        cutoff: f64,
        out: &mut ParticleBuffers2,
    ) -> RemeshStats {
        let max_abs = self.max_abs.take().unwrap_or_else(|| max_abs(&self.nodal));
        let nx = grid.nx.max(1);
        let thr = cutoff.max(0.0) * max_abs;
        // Count pass, zeroing the dropped nodes while each row is in cache.
        let rows = self.nodal.par_chunks_mut(nx).map(|row| {
            let c = count_row(row, thr);
            for v in row.iter_mut() {
                if v.abs() <= thr {
                    *v = 0.0;
                }
            }
            c
        });
        let dropped = count_rows(grid, rows, &mut self.row_counts);
        let (stats, nodes) = fill_counted(
            grid,
            &self.nodal,
            thr,
            max_abs,
            dropped,
            &self.row_counts,
            out,
        );
        self.bounds = nodes.to_bounds(grid);
        stats
    }

    /// Bounding box `[xmin, xmax, ymin, ymax]` of the particles of the last
    /// [`Remesher2::emit`] (None if it created none), found while creating
    /// them: equal to the min/max of their positions without a pass over
    /// them.
    pub fn emitted_bounds(&self) -> Option<[f64; 4]> {
        self.bounds
    }

    /// Nodal weights of the last deposit.
    pub fn nodal(&self) -> &[f64] {
        &self.nodal
    }

    /// Mutable nodal weights of the last deposit.
    pub fn nodal_mut(&mut self) -> &mut Vec<f64> {
        self.max_abs = None;
        &mut self.nodal
    }
}

/// Creates particles at the nodes of `grid` where `|nodal| > cutoff * max|nodal|`
/// (parallel over rows: count, prefix sum, fill disjoint output ranges).
/// `row_counts` is scratch.
pub fn particles_from_nodes(
    grid: &GridSpec2,
    nodal: &[f64],
    cutoff: f64,
    row_counts: &mut Vec<usize>,
    out: &mut ParticleBuffers2,
) -> RemeshStats {
    assert_eq!(nodal.len(), grid.len());
    let max_abs = max_abs(nodal);
    let thr = cutoff.max(0.0) * max_abs;
    let rows = nodal
        .par_chunks(grid.nx.max(1))
        .map(|row| count_row(row, thr));
    let dropped = count_rows(grid, rows, row_counts);
    fill_counted(grid, nodal, thr, max_abs, dropped, row_counts, out).0
}

/// Range of node indices `[imin, imax] x [jmin, jmax]` (empty: min > max).
#[derive(Clone, Copy, Debug)]
struct NodeRange([usize; 4]);

impl NodeRange {
    const EMPTY: Self = Self([usize::MAX, 0, usize::MAX, 0]);

    fn merge(self, o: Self) -> Self {
        let (a, b) = (self.0, o.0);
        Self([
            a[0].min(b[0]),
            a[1].max(b[1]),
            a[2].min(b[2]),
            a[3].max(b[3]),
        ])
    }

    /// Positions of the extreme nodes, computed as the particles' are.
    fn to_bounds(self, grid: &GridSpec2) -> Option<[f64; 4]> {
        let [i0, i1, j0, j1] = self.0;
        (i0 <= i1 && j0 <= j1).then_some([
            grid.x0 + i0 as f64 * grid.h,
            grid.x0 + i1 as f64 * grid.h,
            grid.y0 + j0 as f64 * grid.h,
            grid.y0 + j1 as f64 * grid.h,
        ])
    }
}

/// `max |v|` (parallel).
fn max_abs(v: &[f64]) -> f64 {
    v.par_chunks(8192)
        .map(|c| c.iter().fold(0.0f64, |m, v| m.max(v.abs())))
        .reduce(|| 0.0, f64::max)
}

/// Kept nodes of a row (`|v| > thr`) and the weight and |weight| dropped.
#[inline]
fn count_row(row: &[f64], thr: f64) -> (usize, f64, f64) {
    let mut k = 0;
    let mut d = 0.0;
    let mut da = 0.0;
    for &v in row {
        if v.abs() > thr {
            k += 1;
        } else {
            d += v;
            da += v.abs();
        }
    }
    (k, d, da)
}

/// Row offsets of the particles (`row_counts[j]`: first particle of row
/// `j`) from the per-row [`count_row`] results `rows`; returns the weight and
/// |weight| dropped.
fn count_rows(
    grid: &GridSpec2,
    rows: impl IndexedParallelIterator<Item = (usize, f64, f64)>,
    row_counts: &mut Vec<usize>,
) -> (f64, f64) {
    row_counts.clear();
    row_counts.resize(grid.ny + 1, 0);
    let dropped = row_counts[1..]
        .par_iter_mut()
        .zip(rows)
        .map(|(c, (k, d, da))| {
            *c = k;
            (d, da)
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    for j in 0..grid.ny {
        row_counts[j + 1] += row_counts[j];
    }
    dropped
}

/// Particles at the nodes with `|nodal| > thr`, rows at the offsets
/// `row_counts` ([`count_rows`]).
fn fill_counted(
    grid: &GridSpec2,
    nodal: &[f64],
    thr: f64,
    max_abs: f64,
    (dropped, dropped_abs): (f64, f64),
    row_counts: &[usize],
    out: &mut ParticleBuffers2,
) -> (RemeshStats, NodeRange) {
    let total = row_counts[grid.ny];
    out.x.resize(total, 0.0);
    out.y.resize(total, 0.0);
    out.w.resize(total, 0.0);
    let nodes = fill_rows(
        grid, nodal, thr, row_counts, 0, grid.ny, &mut out.x, &mut out.y, &mut out.w,
    );
    let stats = RemeshStats {
        created: total,
        dropped_weight: dropped,
        dropped_abs_weight: dropped_abs,
        max_abs_weight: max_abs,
        incomplete: 0,
    };
    (stats, nodes)
}

/// Fills the particles of rows `[j0, j1)` into the given output slices
/// (which start at `offsets[j0]`), splitting recursively with rayon::join;
/// returns the range of the nodes that got particles.
#[allow(clippy::too_many_arguments)]
fn fill_rows(
    grid: &GridSpec2,
    nodal: &[f64],
    thr: f64,
    offsets: &[usize],
    j0: usize,
    j1: usize,
    x: &mut [f64],
    y: &mut [f64],
    w: &mut [f64],
) -> NodeRange {
    let nx = grid.nx;
    if j1 - j0 <= 8 || offsets[j1] - offsets[j0] < 4096 {
        let mut k = 0;
        let mut range = NodeRange::EMPTY;
        for j in j0..j1 {
            let yj = grid.y0 + j as f64 * grid.h;
            let k_row = k;
            for (i, &v) in nodal[j * nx..(j + 1) * nx].iter().enumerate() {
                if v.abs() > thr {
                    x[k] = grid.x0 + i as f64 * grid.h;
                    y[k] = yj;
                    w[k] = v;
                    k += 1;
                }
            }
            if k > k_row {
                // Rows are filled left to right: first and last are extreme.
                let col = |p: usize| ((x[p] - grid.x0) / grid.h).round() as usize;
                range = range.merge(NodeRange([col(k_row), col(k - 1), j, j]));
            }
        }
        debug_assert_eq!(k, offsets[j1] - offsets[j0]);
        return range;
    }
    let jm = (j0 + j1) / 2;
    let split = offsets[jm] - offsets[j0];
    let (xa, xb) = x.split_at_mut(split);
    let (ya, yb) = y.split_at_mut(split);
    let (wa, wb) = w.split_at_mut(split);
    let (a, b) = rayon::join(
        || fill_rows(grid, nodal, thr, offsets, j0, jm, xa, ya, wa),
        || fill_rows(grid, nodal, thr, offsets, jm, j1, xb, yb, wb),
    );
    a.merge(b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;

    fn moments(x: &[f64], y: &[f64], w: &[f64]) -> [f64; 6] {
        let mut m = [0.0; 6];
        for p in 0..x.len() {
            m[0] += w[p];
            m[1] += w[p] * x[p];
            m[2] += w[p] * y[p];
            m[3] += w[p] * x[p] * x[p];
            m[4] += w[p] * x[p] * y[p];
            m[5] += w[p] * y[p] * y[p];
        }
        m
    }

    #[test]
    fn remeshing_conserves_moments_and_cutoff_bounds_the_loss() {
        let mut r = SplitMix64::new(99);
        let n = 40_000;
        let h = 0.02;
        // A smooth positive blob sampled at jittered positions.
        let x: Vec<f64> = (0..n).map(|_| r.normal() * 0.3 + 0.1).collect();
        let y: Vec<f64> = (0..n).map(|_| r.normal() * 0.2 - 0.2).collect();
        let w: Vec<f64> = (0..n)
            .map(|k| 1e-3 * (1.0 + 0.5 * ((k as f64) * 0.37).sin()))
            .collect();
        let grid = GridSpec2::covering(&x, &y, h, 3).unwrap();
        let mut rm = Remesher2::new();
        let mut out = ParticleBuffers2::default();
        let s = rm.remesh(&grid, Boundary::Free, &x, &y, &w, 0.0, &mut out);
        assert_eq!(s.incomplete, 0);
        let m0 = moments(&x, &y, &w);
        let m1 = moments(&out.x, &out.y, &out.w);
        for k in 0..6 {
            let scale = m0[0].abs() * 4.0;
            assert!(
                (m0[k] - m1[k]).abs() < 1e-12 * scale,
                "moment {k}: {} vs {}",
                m0[k],
                m1[k]
            );
        }
        // With a cut-off the loss is at most the reported dropped weight.
        let s8 = rm.remesh(&grid, Boundary::Free, &x, &y, &w, 1e-8, &mut out);
        // The nodal field now equals the P2M of the emitted particles.
        let mut again = vec![0.0; grid.len()];
        P2m::new().p2m_2d(&grid, Boundary::Free, &out.x, &out.y, &out.w, &mut again);
        let e = again
            .iter()
            .zip(rm.nodal())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            e < 1e-13 * s8.max_abs_weight,
            "nodal vs P2M of emitted particles: {e}"
        );
        let m8 = moments(&out.x, &out.y, &out.w);
        assert!(
            s8.created < s.created,
            "cut-off removed nothing: {} vs {}",
            s8.created,
            s.created
        );
        assert!((m8[0] + s8.dropped_weight - m0[0]).abs() < 1e-12 * m0[0].abs());
        assert!(
            s8.dropped_abs_weight
                <= 1e-8 * s8.max_abs_weight * (s.created - s8.created) as f64 + 1e-300
        );
        // The bounds found while emitting are those of the particles.
        let mm = |v: &[f64]| {
            let lo = v.iter().fold(f64::INFINITY, |m, &a| m.min(a));
            (lo, v.iter().fold(f64::NEG_INFINITY, |m, &a| m.max(a)))
        };
        let ((x0, x1), (y0, y1)) = (mm(&out.x), mm(&out.y));
        assert_eq!(rm.emitted_bounds(), Some([x0, x1, y0, y1]));
        // Particles sit on lattice nodes of the grid.
        for p in 0..out.x.len() {
            let (sx, sy) = grid.coords(out.x[p], out.y[p]);
            assert!((sx - sx.round()).abs() < 1e-9 && (sy - sy.round()).abs() < 1e-9);
        }
        // Remeshing lattice particles is the identity (up to round-off in the
        // grid coordinates, which creates neighbours of weight ~1e-16 w that
        // a tiny cut-off removes).
        let (x2, y2, w2) = (out.x.clone(), out.y.clone(), out.w.clone());
        let mut out2 = ParticleBuffers2::default();
        rm.remesh(&grid, Boundary::Free, &x2, &y2, &w2, 1e-12, &mut out2);
        assert_eq!(out2.x.len(), x2.len());
        let e = out2
            .w
            .iter()
            .zip(&w2)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let wmax = w2.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(
            e < 1e-13 * wmax,
            "identity remesh changed weights by {e} (max {wmax})"
        );
    }

    #[test]
    fn periodic_remeshing_wraps_and_conserves_weight() {
        let mut r = SplitMix64::new(4);
        let n = 5000;
        let grid = GridSpec2::periodic_box(0.0, 0.0, 1.0, 1.0, 32, 32);
        let x: Vec<f64> = (0..n).map(|_| r.uniform(-0.5, 1.5)).collect();
        let y: Vec<f64> = (0..n).map(|_| r.uniform(-0.5, 1.5)).collect();
        let w: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let mut rm = Remesher2::new();
        let mut out = ParticleBuffers2::default();
        let s = rm.remesh(&grid, Boundary::Periodic, &x, &y, &w, 0.0, &mut out);
        assert_eq!(s.incomplete, 0);
        let a: f64 = w.iter().sum();
        let b: f64 = out.w.iter().sum();
        assert!((a - b).abs() < 1e-11, "{a} vs {b}");
        assert!(out.x.iter().all(|&v| (0.0..1.0).contains(&v)));
    }
}
