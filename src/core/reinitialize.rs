//! Reinitialisation of a level-set function to a signed distance on a band
//! (section 5 of the notes; Sethian 1996 for fast marching, Zhao 2005 for
//! fast sweeping).
//!
//! Both methods share the same two stages:
//!
//! 1. **Interface nodes** (a sign change to an axis neighbour) get their
//!    distance from the linear crossings along each axis, combined as
//!    `d = (sum_a d_a^-2)^-1/2` (Chopp 2001; what scikit-fmm does): the
//!    crossings are located to second order, so the zero level set stays in
//!    place to `O(h^2)`. These nodes are frozen. Parallel over nodes.
//! 2. **The rest of the band** solves `|grad T| = 1` with the first-order
//!    upwind Godunov discretisation, outward from the interface nodes on
//!    both sides at once (on `|T|`, the sign being kept from the input):
//!    fast marching (a binary heap; stops at the band edge, so its cost is
//!    `O(n_band log n_band)`) or fast sweeping (`2^d` Gauss-Seidel orderings,
//!    repeated until nothing changes; `O(n_grid)` per sweep).
//!
//! Nodes beyond the band get `sign(phi) * band`. Grids are node-centred with
//! x-fastest indexing (`i + nx (j + ny k)`, as in [`crate::core::grid`]); a
//! 2D grid is a 3D one with `nz = 1`. The scratch (status, heap) lives in
//! [`Reinitializer`] and is reused: nothing is allocated once it has grown.
use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rayon::prelude::*;

/// Which reinitialisation algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReinitMethod {
    /// Fast marching (Sethian): heap-ordered, band-limited.
    FastMarching,
    /// Fast sweeping (Zhao): Gauss-Seidel sweeps in alternating orderings.
    FastSweeping,
}

impl ReinitMethod {
    /// The scene name of the method.
    pub fn name(self) -> &'static str {
        match self {
            ReinitMethod::FastMarching => "fast_marching",
            ReinitMethod::FastSweeping => "fast_sweeping",
        }
    }
}

/// How the interface nodes (a sign change to an axis neighbour) get their
/// distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InterfaceInit {
    /// From the linear axis crossings (for a `phi` that is not a distance;
    /// moves the zero level set by `O(h^2 kappa)` per call).
    Crossings,
    /// `|phi| / |grad phi|` at the interface nodes (centred differences):
    /// keeps the zero level set in place where `|grad phi|` varies slowly
    /// (`O(h^2)` shift from its variation, none from the curvature), and
    /// restores `|grad phi| = 1` there.
    Normalised,
    /// Keep `|phi|` as it is at the interface nodes and at every node with
    /// `|phi| < tube` (for a `phi` that is already a distance near the
    /// interface, e.g. carried by particles): the zero level set and the
    /// values it is interpolated from are not touched, however often the
    /// field is reinitialised; only the band beyond the tube is rebuilt.
    Keep {
        /// Half-width of the kept tube (a distance; 0 keeps the interface
        /// nodes only).
        tube: f64,
    },
}

/// What one reinitialisation did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReinitStats {
    /// Interface nodes (sign change to a neighbour), frozen.
    pub interface: usize,
    /// Nodes given a distance below the band width.
    pub band: usize,
    /// Gauss-Seidel sweeps done (fast sweeping only).
    pub sweeps: usize,
}

const FAR: u8 = 0;
const TRIAL: u8 = 1;
const KNOWN: u8 = 2;

/// A heap entry: the bits of a distance `t >= 0` (which order as the
/// numbers do) and the node; `Reverse` makes the max-heap pop the smallest.
type Entry = Reverse<(u64, u32)>;

#[inline]
fn entry(t: f64, i: usize) -> Entry {
    debug_assert!(t >= 0.0);
    Reverse((t.to_bits(), i as u32))
}

/// Reusable scratch for [`Reinitializer::run`].
#[derive(Debug, Default)]
pub struct Reinitializer {
    /// |T| per node.
    dist: Vec<f64>,
    /// FAR / TRIAL / KNOWN per node.
    status: Vec<u8>,
    heap: BinaryHeap<Entry>,
    /// The frozen (interface and kept) nodes, seeds of the march.
    seeds: Vec<usize>,
}

/// Node-centred grid shape `[nx, ny, nz]` with strides.
#[derive(Debug, Clone, Copy)]
struct Shape {
    n: [usize; 3],
    stride: [usize; 3],
}

impl Shape {
    fn new(n: [usize; 3]) -> Self {
        Shape {
            n,
            stride: [1, n[0], n[0] * n[1]],
        }
    }
    /// Coordinates of node `i` (two divisions).
    #[inline]
    fn coords(&self, i: usize) -> [usize; 3] {
        let r = i / self.n[0];
        [i % self.n[0], r % self.n[1], r / self.n[1]]
    }
    /// [`Shape::neighbours`] of node `i` at coordinates `c` (no division).
    #[inline]
    fn neighbours_at(&self, i: usize, c: [usize; 3], a: usize) -> [Option<usize>; 2] {
        let s = self.stride[a];
        [
            (c[a] > 0).then(|| i - s),
            (c[a] + 1 < self.n[a]).then(|| i + s),
        ]
    }
    fn dims(&self) -> usize {
        if self.n[2] > 1 {
            3
        } else {
            2
        }
    }
}

/// Upwind Godunov update of `|grad T| = 1` at node `i` from the smallest
/// accepted neighbour per axis (`a` unsorted, `INFINITY` for none).
/// Cost: a sort of 3 numbers and up to 3 square roots.
#[inline]
fn eikonal(mut a: [f64; 3], h: f64) -> f64 {
    a.sort_unstable_by(f64::total_cmp);
    let mut t = a[0] + h;
    if t <= a[1] {
        return t;
    }
    // Two axes: (t - a0)^2 + (t - a1)^2 = h^2.
    let s = a[0] + a[1];
    let disc = s * s - 2.0 * (a[0] * a[0] + a[1] * a[1] - h * h);
    t = 0.5 * (s + disc.max(0.0).sqrt());
    if t <= a[2] {
        return t;
    }
    let s = a[0] + a[1] + a[2];
    let q = a[0] * a[0] + a[1] * a[1] + a[2] * a[2] - h * h;
    let disc = s * s - 3.0 * q;
    (s + disc.max(0.0).sqrt()) / 3.0
}

impl Reinitializer {
    /// Empty scratch.
    pub fn new() -> Self {
        Self::default()
    }

    /// Replaces `phi` (node-centred grid of shape `n = [nx, ny, nz]`, spacing
    /// `h`) by the signed distance to its zero level set, within `band`
    /// (a distance) of it; nodes farther get `sign(phi) * band`.
    pub fn run(
        &mut self,
        method: ReinitMethod,
        n: [usize; 3],
        h: f64,
        band: f64,
        phi: &mut [f64],
    ) -> ReinitStats {
        self.run_with(method, InterfaceInit::Crossings, n, h, band, phi)
    }

    /// [`Reinitializer::run`] with a choice of interface initialisation.
    pub fn run_with(
        &mut self,
        method: ReinitMethod,
        init: InterfaceInit,
        n: [usize; 3],
        h: f64,
        band: f64,
        phi: &mut [f64],
    ) -> ReinitStats {
        let shape = Shape::new(n);
        let len = n[0] * n[1] * n[2];
        assert_eq!(phi.len(), len, "phi has the wrong size for the grid");
        assert!(
            len <= u32::MAX as usize,
            "grid of {len} nodes: at most 2^32 - 1"
        );
        self.dist.resize(len, 0.0);
        self.status.resize(len, FAR);
        let keep = match init {
            InterfaceInit::Keep { tube } => Some(tube),
            _ => None,
        };
        let normalised = init == InterfaceInit::Normalised;
        let interface = self.initialise(shape, h, phi, keep, normalised);
        let mut stats = ReinitStats {
            interface,
            ..Default::default()
        };
        match method {
            ReinitMethod::FastMarching => self.march(shape, h, band),
            ReinitMethod::FastSweeping => stats.sweeps = self.sweep(shape, h, band),
        }
        // Write back with the input's sign, clamped at the band; parallel.
        // Cost: one pass over the grid.
        let dist = &self.dist;
        stats.band = phi
            .par_iter_mut()
            .zip(dist.par_iter())
            .map(|(p, &d)| {
                let inside = d < band;
                let d = d.min(band);
                *p = if *p < 0.0 { -d } else { d };
                usize::from(inside)
            })
            .sum();
        stats
    }

    /// Stage 1: interface distances from the axis crossings, FAR elsewhere;
    /// collects the frozen nodes in `seeds`. Parallel over grid rows. Cost:
    /// `2 d` neighbour reads per node, the crossings only where the sign
    /// changes.
    fn initialise(
        &mut self,
        shape: Shape,
        h: f64,
        phi: &[f64],
        keep: Option<f64>,
        normalised: bool,
    ) -> usize {
        let dims = shape.dims();
        let nx = shape.n[0];
        self.dist
            .par_chunks_mut(nx)
            .zip(self.status.par_chunks_mut(nx))
            .enumerate()
            .for_each(|(row, (dist, status))| {
                let c0 = [0, row % shape.n[1], row / shape.n[1]];
                for (x, (d, s)) in dist.iter_mut().zip(status.iter_mut()).enumerate() {
                    let i = row * nx + x;
                    let c = [x, c0[1], c0[2]];
                    let p = phi[i];
                    (*d, *s) = (f64::INFINITY, FAR);
                    if p == 0.0 {
                        (*d, *s) = (0.0, KNOWN);
                        continue;
                    }
                    if keep.is_some_and(|tube| p.abs() < tube) {
                        (*d, *s) = (p.abs(), KNOWN);
                        continue;
                    }
                    let mut inv2 = 0.0;
                    for a in 0..dims {
                        let mut da = f64::INFINITY;
                        for j in shape.neighbours_at(i, c, a).into_iter().flatten() {
                            let q = phi[j];
                            if p * q < 0.0 || q == 0.0 {
                                da = da.min(h * p / (p - q));
                            }
                        }
                        if da.is_finite() {
                            let da = da.max(1e-12 * h);
                            inv2 += 1.0 / (da * da);
                        }
                    }
                    if inv2 == 0.0 {
                        continue;
                    }
                    let dist = if keep.is_some() {
                        p.abs()
                    } else if normalised {
                        let mut g2 = 0.0;
                        for a in 0..dims {
                            let [lo, hi] = shape.neighbours_at(i, c, a);
                            let (l, u) = (lo.map_or(p, |j| phi[j]), hi.map_or(p, |j| phi[j]));
                            let span = if lo.is_some() && hi.is_some() {
                                2.0 * h
                            } else {
                                h
                            };
                            g2 += ((u - l) / span).powi(2);
                        }
                        if g2 > 0.0 {
                            p.abs() / g2.sqrt()
                        } else {
                            1.0 / inv2.sqrt()
                        }
                    } else {
                        1.0 / inv2.sqrt()
                    };
                    (*d, *s) = (dist, KNOWN);
                }
            });
        self.seeds.clear();
        let status = &self.status;
        self.seeds.par_extend(
            (0..status.len())
                .into_par_iter()
                .filter(|&i| status[i] == KNOWN),
        );
        self.seeds.len()
    }

    /// Smallest accepted |T| along each axis around node `i` at
    /// coordinates `c`.
    #[inline]
    fn upwind_at(&self, shape: Shape, i: usize, c: [usize; 3], known_only: bool) -> [f64; 3] {
        let mut a = [f64::INFINITY; 3];
        for (ax, slot) in a.iter_mut().enumerate().take(shape.dims()) {
            for j in shape.neighbours_at(i, c, ax).into_iter().flatten() {
                if !known_only || self.status[j] == KNOWN {
                    *slot = slot.min(self.dist[j]);
                }
            }
        }
        a
    }

    /// Stage 2 by fast marching. Cost: `O(n_band log n_band)`, sequential
    /// (the heap order is inherently serial); two divisions per accepted
    /// node, its neighbours' coordinates follow from its own.
    fn march(&mut self, shape: Shape, h: f64, band: f64) {
        self.heap.clear();
        let dims = shape.dims();
        let seeds = std::mem::take(&mut self.seeds);
        for &i in &seeds {
            let c = shape.coords(i);
            self.push_neighbours(shape, h, i, c, dims, true);
        }
        self.seeds = seeds;
        while let Some(Reverse((bits, i))) = self.heap.pop() {
            let (t, i) = (f64::from_bits(bits), i as usize);
            if self.status[i] == KNOWN || t > self.dist[i] {
                continue; // stale entry
            }
            self.status[i] = KNOWN;
            if t > band {
                break;
            }
            let c = shape.coords(i);
            self.push_neighbours(shape, h, i, c, dims, false);
        }
    }

    /// Updates the unaccepted axis neighbours of node `i` (coordinates `c`)
    /// from the accepted nodes and pushes those that improve (`seeding`:
    /// the FAR ones only, as the trial set's first members).
    #[inline]
    fn push_neighbours(
        &mut self,
        shape: Shape,
        h: f64,
        i: usize,
        c: [usize; 3],
        dims: usize,
        seeding: bool,
    ) {
        for a in 0..dims {
            let s = shape.stride[a];
            for (j, ok, delta) in [
                (i.wrapping_sub(s), c[a] > 0, usize::MAX),
                (i + s, c[a] + 1 < shape.n[a], 1),
            ] {
                if !ok {
                    continue;
                }
                let st = self.status[j];
                if st == KNOWN || (seeding && st != FAR) {
                    continue;
                }
                let mut cj = c;
                cj[a] = c[a].wrapping_add(delta);
                let tj = eikonal(self.upwind_at(shape, j, cj, true), h);
                if tj < self.dist[j] {
                    self.dist[j] = tj;
                    self.status[j] = TRIAL;
                    self.heap.push(entry(tj, j));
                }
            }
        }
    }

    /// Stage 2 by fast sweeping: `2^d` orderings per round until a round
    /// changes nothing by more than `1e-12 h`. Cost: `O(n_grid)` per sweep,
    /// sequential (Gauss-Seidel); nodes whose neighbours are all beyond the
    /// band are skipped after one comparison.
    fn sweep(&mut self, shape: Shape, h: f64, band: f64) -> usize {
        let dims = shape.dims();
        let [nx, ny, nz] = shape.n;
        let orderings = 1usize << dims;
        let mut sweeps = 0;
        for _round in 0..8 {
            let mut changed = false;
            for o in 0..orderings {
                sweeps += 1;
                let (fx, fy, fz) = (o & 1 != 0, o & 2 != 0, o & 4 != 0);
                for kk in 0..nz {
                    let k = if fz { nz - 1 - kk } else { kk };
                    for jj in 0..ny {
                        let j = if fy { ny - 1 - jj } else { jj };
                        let row = nx * (j + ny * k);
                        for ii in 0..nx {
                            let x = if fx { nx - 1 - ii } else { ii };
                            let i = row + x;
                            if self.status[i] == KNOWN {
                                continue;
                            }
                            let a = self.upwind_at(shape, i, [x, j, k], false);
                            if a[0].min(a[1]).min(a[2]) >= band {
                                continue;
                            }
                            let t = eikonal(a, h);
                            if t < self.dist[i] - 1e-12 * h {
                                self.dist[i] = t;
                                changed = true;
                            }
                        }
                    }
                }
            }
            if !changed {
                break;
            }
        }
        sweeps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Circle of radius `r` at `c` on the unit square with `n` nodes a side,
    /// given as the non-distance `phi = (|x - c|^2 - r^2) / (2 r)` scaled by
    /// `s(x) = 1 + x` so that `|grad phi|` varies by a factor of 2.
    fn distorted_circle(n: usize, c: [f64; 2], r: f64) -> (f64, Vec<f64>) {
        let h = 1.0 / (n - 1) as f64;
        let phi = (0..n * n)
            .map(|k| {
                let (x, y) = ((k % n) as f64 * h, (k / n) as f64 * h);
                let q = (x - c[0]).powi(2) + (y - c[1]).powi(2);
                (q - r * r) / (2.0 * r) * (1.0 + x)
            })
            .collect();
        (h, phi)
    }

    /// Largest |distance to the exact circle| of the zero crossings of `phi`
    /// along grid edges, and the largest ||grad phi| - 1| over band nodes
    /// at least 2h from the interface and the border (centred differences).
    fn errors(n: usize, h: f64, c: [f64; 2], r: f64, phi: &[f64], band: f64) -> (f64, f64) {
        let mut shift: f64 = 0.0;
        let mut grad: f64 = 0.0;
        for j in 1..n - 1 {
            for i in 1..n - 1 {
                let k = i + n * j;
                let (x, y) = (i as f64 * h, j as f64 * h);
                for (dk, dx, dy) in [(1, h, 0.0), (n, 0.0, h)] {
                    let (p, q) = (phi[k], phi[k + dk]);
                    if p * q < 0.0 {
                        let s = p / (p - q);
                        let (cx, cy) = (x + s * dx, y + s * dy);
                        let d = ((cx - c[0]).hypot(cy - c[1]) - r).abs();
                        shift = shift.max(d);
                    }
                }
                let dist = ((x - c[0]).hypot(y - c[1]) - r).abs();
                if dist > 2.0 * h && dist < band - 2.0 * h {
                    let gx = (phi[k + 1] - phi[k - 1]) / (2.0 * h);
                    let gy = (phi[k + n] - phi[k - n]) / (2.0 * h);
                    grad = grad.max((gx.hypot(gy) - 1.0).abs());
                }
            }
        }
        (shift, grad)
    }

    #[test]
    fn both_methods_keep_the_interface_and_reach_unit_gradient() {
        let (c, r) = ([0.52, 0.47], 0.3);
        for method in [ReinitMethod::FastMarching, ReinitMethod::FastSweeping] {
            let mut shifts = Vec::new();
            for n in [65, 129, 257] {
                let (h, mut phi) = distorted_circle(n, c, r);
                let band = 8.0 * h;
                let mut re = Reinitializer::new();
                let stats = re.run(method, [n, n, 1], h, band, &mut phi);
                let (shift, grad) = errors(n, h, c, r, &phi, band);
                shifts.push(shift / h);
                eprintln!(
                    "{} n = {n}: shift {:.3e} h, max ||grad| - 1| {grad:.3e}",
                    method.name(),
                    shift / h
                );
                assert!(
                    shift < 0.05 * h && grad < 0.05,
                    "{} n = {n}: interface shift {:.2e} h, max ||grad phi| - 1| = {grad:.3e}, stats {stats:?}",
                    method.name(),
                    shift / h
                );
                // Exact distance of every band node to within first-order error.
                let mut worst: f64 = 0.0;
                for (k, &p) in phi.iter().enumerate() {
                    let (x, y) = ((k % n) as f64 * h, (k / n) as f64 * h);
                    let d = (x - c[0]).hypot(y - c[1]) - r;
                    if d.abs() < band - 2.0 * h {
                        worst = worst.max((p - d).abs());
                    }
                }
                assert!(
                    worst < 0.5 * h,
                    "{} n = {n}: largest distance error {:.3} h",
                    method.name(),
                    worst / h
                );
            }
            eprintln!(
                "{}: interface shift / h at n = 65, 129, 257: {shifts:?}",
                method.name()
            );
        }
    }

    #[test]
    fn marching_and_sweeping_agree_and_3d_sphere_is_a_distance() {
        let (h, phi0) = distorted_circle(129, [0.5, 0.5], 0.27);
        let (mut a, mut b) = (phi0.clone(), phi0);
        let mut re = Reinitializer::new();
        re.run(ReinitMethod::FastMarching, [129, 129, 1], h, 0.1, &mut a);
        let sweeps = re
            .run(ReinitMethod::FastSweeping, [129, 129, 1], h, 0.1, &mut b)
            .sweeps;
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        eprintln!("marching vs sweeping: max diff {diff:e}, {sweeps} sweeps");
        assert!(
            diff < 1e-10,
            "marching vs sweeping differ by {diff:e} ({sweeps} sweeps)"
        );
        // Sphere, radius 0.3, n = 49.
        let n = 49;
        let h = 1.0 / (n - 1) as f64;
        let c = [0.51, 0.48, 0.5];
        let node = |k: usize| {
            let (i, j, l) = (k % n, (k / n) % n, k / (n * n));
            [i as f64 * h, j as f64 * h, l as f64 * h]
        };
        let exact = |p: [f64; 3]| {
            ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt() - 0.3
        };
        for method in [ReinitMethod::FastMarching, ReinitMethod::FastSweeping] {
            let mut phi: Vec<f64> = (0..n * n * n)
                .map(|k| {
                    let d = exact(node(k));
                    d * (1.0 + d) * (1.5 + node(k)[2])
                })
                .collect();
            re.run(method, [n, n, n], h, 6.0 * h, &mut phi);
            let worst = (0..n * n * n)
                .filter(|&k| exact(node(k)).abs() < 4.0 * h)
                .map(|k| (phi[k] - exact(node(k))).abs())
                .fold(0.0, f64::max);
            eprintln!(
                "sphere ({}): largest distance error {:.3} h",
                method.name(),
                worst / h
            );
            assert!(
                worst < 0.5 * h,
                "sphere ({}): largest distance error {:.3} h",
                method.name(),
                worst / h
            );
        }
    }
}
