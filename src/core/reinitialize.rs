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
//!    fast marching (a radix heap, which fast marching's monotone order
//!    allows; stops at the band edge, so its cost is `O(n_band)` pushes and
//!    pops) or fast sweeping (`2^d` Gauss-Seidel orderings, repeated until
//!    nothing changes; `O(n_grid)` per sweep). The two sides of the
//!    interface are independent once the interface nodes are frozen, and
//!    run on two threads.
//!
//! Nodes beyond the band get `sign(phi) * band`. Grids are node-centred with
//! x-fastest indexing (`i + nx (j + ny k)`, as in [`crate::core::grid`]); a
//! 2D grid is a 3D one with `nz = 1`. The scratch (status, heap) lives in
//! [`Reinitializer`] and is reused: nothing is allocated once it has grown.
use std::sync::atomic::Ordering::Relaxed;
use std::sync::atomic::{AtomicU64, AtomicU8};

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

/// A monotone priority queue (radix heap; Ahuja et al. 1990) on the bits
/// of distances `t >= 0`, which order as the numbers do. Fast marching
/// pops in nondecreasing order and never pushes below the last pop (the
/// upwind update is at least its smallest accepted neighbour; a key that
/// rounding puts below it is raised to it), so bucket `b` holds the keys
/// whose highest bit differing from the last pop is bit `b - 1`. Cost:
/// `O(1)` per push, amortised `O(log range)` per pop, against `O(log n)`
/// sift moves through a binary heap for both.
#[derive(Debug)]
struct RadixHeap {
    last: u64,
    /// Bit `b - 1` set when bucket `b >= 1` is not empty.
    occupied: u64,
    buckets: Vec<Vec<(u64, u32)>>,
    /// The bucket being redistributed (keeps its capacity).
    spill: Vec<(u64, u32)>,
}

impl Default for RadixHeap {
    fn default() -> Self {
        RadixHeap {
            last: 0,
            occupied: 0,
            buckets: (0..65).map(|_| Vec::new()).collect(),
            spill: Vec::new(),
        }
    }
}

impl RadixHeap {
    fn clear(&mut self) {
        self.buckets.iter_mut().for_each(Vec::clear);
        (self.last, self.occupied) = (0, 0);
    }

    #[inline]
    fn bucket(last: u64, key: u64) -> usize {
        (64 - (key ^ last).leading_zeros()) as usize
    }

    #[inline]
    fn push(&mut self, t: f64, node: usize) {
        debug_assert!(t >= 0.0);
        let key = t.to_bits().max(self.last);
        self.put(key, node as u32);
    }

    #[inline]
    fn put(&mut self, key: u64, node: u32) {
        let b = Self::bucket(self.last, key);
        self.buckets[b].push((key, node));
        if b > 0 {
            self.occupied |= 1 << (b - 1);
        }
    }

    /// The smallest key, as a distance, and its node (ties in no
    /// particular order).
    #[inline]
    fn pop(&mut self) -> Option<(f64, usize)> {
        if self.buckets[0].is_empty() {
            if self.occupied == 0 {
                return None;
            }
            let b = self.occupied.trailing_zeros() as usize + 1;
            self.occupied &= !(1 << (b - 1));
            let mut spill = std::mem::take(&mut self.spill);
            std::mem::swap(&mut spill, &mut self.buckets[b]);
            self.last = spill.iter().map(|e| e.0).min().unwrap_or(self.last);
            for &(key, node) in &spill {
                self.put(key, node);
            }
            spill.clear();
            self.spill = spill;
        }
        self.buckets[0]
            .pop()
            .map(|(key, node)| (f64::from_bits(key), node as usize))
    }
}

/// Reusable scratch for [`Reinitializer::run`].
#[derive(Debug, Default)]
pub struct Reinitializer {
    /// |T| per node, as `f64` bits.
    dist: Vec<AtomicU64>,
    /// FAR / TRIAL / KNOWN per node.
    status: Vec<AtomicU8>,
    /// One queue per side of the interface (`phi > 0`, `phi < 0`).
    heaps: [RadixHeap; 2],
    /// The frozen (interface and kept) nodes, seeds of the march.
    seeds: Vec<usize>,
    /// Per grid row: whether it holds a frozen node.
    seeded_rows: Vec<bool>,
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
    /// The axis-`a` neighbours of node `i` at coordinates `c` (no division).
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

/// The smaller of two numbers that are not NaN (one instruction, where
/// `f64::min` also orders NaN).
#[inline]
fn lesser(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

/// The larger of two numbers that are not NaN.
#[inline]
fn greater(a: f64, b: f64) -> f64 {
    if a < b {
        b
    } else {
        a
    }
}

/// Upwind Godunov update of `|grad T| = 1` at node `i` from the smallest
/// accepted neighbour per axis (`a` unsorted, `INFINITY` for none).
/// Cost: a 3-number sorting network (branch-free) and up to 3 square
/// roots.
#[inline]
fn eikonal(a: [f64; 3], h: f64) -> f64 {
    let (lo, hi) = (lesser(a[0], a[1]), greater(a[0], a[1]));
    let mid = greater(lo, a[2]);
    let a = [lesser(lo, a[2]), lesser(mid, hi), greater(mid, hi)];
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

/// The march's view of the grid, shared by the two sides.
///
/// The sides never touch each other's nodes: a node that is not frozen
/// has no axis neighbour of the other sign or at zero (it would be an
/// interface node), so the side of `phi > 0` reads and writes only nodes
/// with `phi > 0` and frozen ones, which nobody writes; the same for
/// `phi < 0`. The two sides therefore run on two threads with results
/// independent of their timing; the atomics (relaxed, plain loads and
/// stores on common hardware) only make the sharing expressible.
#[derive(Clone, Copy)]
struct Field<'a> {
    shape: Shape,
    h: f64,
    band: f64,
    phi: &'a [f64],
    dist: &'a [AtomicU64],
    status: &'a [AtomicU8],
}

impl Field<'_> {
    #[inline]
    fn dist(&self, i: usize) -> f64 {
        f64::from_bits(self.dist[i].load(Relaxed))
    }
    #[inline]
    fn set_dist(&self, i: usize, t: f64) {
        self.dist[i].store(t.to_bits(), Relaxed);
    }
    #[inline]
    fn status(&self, i: usize) -> u8 {
        self.status[i].load(Relaxed)
    }
    #[inline]
    fn set_status(&self, i: usize, s: u8) {
        self.status[i].store(s, Relaxed);
    }
    #[inline]
    fn on_side(&self, i: usize, positive: bool) -> bool {
        let p = self.phi[i];
        if positive {
            p > 0.0
        } else {
            p < 0.0
        }
    }

    /// Smallest accepted |T| along each axis around node `i` at
    /// coordinates `c`.
    #[inline]
    fn upwind_at(&self, i: usize, c: [usize; 3], known_only: bool) -> [f64; 3] {
        let mut a = [f64::INFINITY; 3];
        for (ax, slot) in a.iter_mut().enumerate().take(self.shape.dims()) {
            for j in self.shape.neighbours_at(i, c, ax).into_iter().flatten() {
                if !known_only || self.status(j) == KNOWN {
                    *slot = lesser(*slot, self.dist(j));
                }
            }
        }
        a
    }

    /// Stage 2 by fast marching on one side. Cost: `O(n_side)` pushes and
    /// pops of the radix heap, sequential (the heap order is inherently
    /// serial; the two sides run in parallel); two divisions per accepted
    /// node, its neighbours' coordinates follow from its own.
    fn march(&self, heap: &mut RadixHeap, seeds: &[usize], positive: bool) {
        heap.clear();
        let dims = self.shape.dims();
        for &i in seeds {
            if self.on_side(i, positive) {
                self.push_neighbours(heap, i, self.shape.coords(i), dims, true);
            }
        }
        while let Some((t, i)) = heap.pop() {
            if self.status(i) == KNOWN {
                continue; // stale entry
            }
            // The node's best value (up to a key raised to the last pop):
            // no other entry of it is smaller than the one popped.
            self.set_status(i, KNOWN);
            if t > self.band {
                break;
            }
            self.push_neighbours(heap, i, self.shape.coords(i), dims, false);
        }
    }

    /// Updates the unaccepted axis neighbours of node `i` (coordinates `c`)
    /// from the accepted nodes and pushes those that improve (`seeding`:
    /// the FAR ones only, as the trial set's first members).
    #[inline]
    fn push_neighbours(
        &self,
        heap: &mut RadixHeap,
        i: usize,
        c: [usize; 3],
        dims: usize,
        seeding: bool,
    ) {
        for a in 0..dims {
            let s = self.shape.stride[a];
            for (j, ok, delta) in [
                (i.wrapping_sub(s), c[a] > 0, usize::MAX),
                (i + s, c[a] + 1 < self.shape.n[a], 1),
            ] {
                if !ok {
                    continue;
                }
                let st = self.status(j);
                if st == KNOWN || (seeding && st != FAR) {
                    continue;
                }
                let mut cj = c;
                cj[a] = c[a].wrapping_add(delta);
                let tj = eikonal(self.upwind_at(j, cj, true), self.h);
                // A FAR node's distance is not set.
                if st == FAR || tj < self.dist(j) {
                    self.set_dist(j, tj);
                    self.set_status(j, TRIAL);
                    heap.push(tj, j);
                }
            }
        }
    }

    /// Stage 2 by fast sweeping on one side: `2^d` orderings per round
    /// until a round changes nothing by more than `1e-12 h`; returns the
    /// sweeps done. Cost: `O(n_grid)` per sweep, sequential (Gauss-Seidel;
    /// the two sides run in parallel); nodes of the other side, and nodes
    /// whose neighbours are all beyond the band, are skipped after one
    /// comparison.
    fn sweep(&self, positive: bool) -> usize {
        let [nx, ny, nz] = self.shape.n;
        let orderings = 1usize << self.shape.dims();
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
                            if !self.on_side(i, positive) || self.status(i) == KNOWN {
                                continue;
                            }
                            let a = self.upwind_at(i, [x, j, k], false);
                            if a[0].min(a[1]).min(a[2]) >= self.band {
                                continue;
                            }
                            let t = eikonal(a, self.h);
                            if t < self.dist(i) - 1e-12 * self.h {
                                self.set_dist(i, t);
                                self.set_status(i, TRIAL);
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
        self.dist.resize_with(len, || AtomicU64::new(0));
        self.status.resize_with(len, || AtomicU8::new(FAR));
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
        let field = Field {
            shape,
            h,
            band,
            phi,
            dist: &self.dist[..len],
            status: &self.status[..len],
        };
        let seeds = &self.seeds;
        let [pos, neg] = &mut self.heaps;
        match method {
            ReinitMethod::FastMarching => {
                rayon::join(
                    || field.march(pos, seeds, true),
                    || field.march(neg, seeds, false),
                );
            }
            ReinitMethod::FastSweeping => {
                // Sweeping reads every neighbour's distance.
                field
                    .dist
                    .par_iter()
                    .zip(field.status.par_iter())
                    .filter(|(_, s)| s.load(Relaxed) == FAR)
                    .for_each(|(d, _)| d.store(f64::INFINITY.to_bits(), Relaxed));
                let (a, b) = rayon::join(|| field.sweep(true), || field.sweep(false));
                stats.sweeps = a.max(b);
            }
        }
        // Write back with the input's sign, clamped at the band; parallel.
        // Cost: one pass over the grid.
        let (dist, status) = (&self.dist[..len], &self.status[..len]);
        stats.band = phi
            .par_iter_mut()
            .zip(dist.par_iter().zip(status.par_iter()))
            .map(|(p, (d, s))| {
                let d = match s.load(Relaxed) {
                    FAR => f64::INFINITY,
                    _ => f64::from_bits(d.load(Relaxed)),
                };
                let inside = d < band;
                let d = d.min(band);
                *p = if *p < 0.0 { -d } else { d };
                usize::from(inside)
            })
            .sum();
        stats
    }

    /// Stage 1: interface distances from the axis crossings, FAR elsewhere
    /// (their distance left unset); collects the frozen nodes in `seeds`.
    /// Parallel over grid rows. Cost: `2 d` neighbour reads and products
    /// per node, the crossings only where the sign changes.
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
        let len = phi.len();
        let [_, sy, sz] = shape.stride;
        // Below this |phi| a node is kept (0: none).
        let tube = keep.unwrap_or(0.0);
        self.seeded_rows.resize(len / nx, false);
        self.dist[..len]
            .par_chunks(nx)
            .zip(self.status[..len].par_chunks(nx))
            .zip(self.seeded_rows.par_iter_mut())
            .enumerate()
            .for_each(|(row, ((dist, status), seeded))| {
                *seeded = false;
                let c0 = [0, row % shape.n[1], row / shape.n[1]];
                // Whether the row's nodes have all their axis neighbours
                // off the row in the grid.
                let inner = c0[1] > 0
                    && c0[1] + 1 < shape.n[1]
                    && (dims == 2 || (c0[2] > 0 && c0[2] + 1 < shape.n[2]));
                for (x, (d, s)) in dist.iter().zip(status.iter()).enumerate() {
                    let i = row * nx + x;
                    let c = [x, c0[1], c0[2]];
                    let p = phi[i];
                    // Fast path: every neighbour strictly of p's sign and
                    // p not kept.
                    if inner && x > 0 && x + 1 < nx {
                        // Independent tests (`&`, not `&&`): no branches.
                        let same = |q: f64| p * q > 0.0;
                        let mut plain = same(phi[i - 1]) & same(phi[i + 1]);
                        plain &= same(phi[i - sy]) & same(phi[i + sy]);
                        if dims == 3 {
                            plain &= same(phi[i - sz]) & same(phi[i + sz]);
                        }
                        if plain & (p.abs() >= tube) {
                            s.store(FAR, Relaxed);
                            continue;
                        }
                    }
                    let set = |v: f64, st: u8| {
                        d.store(v.to_bits(), Relaxed);
                        s.store(st, Relaxed);
                    };
                    *seeded = true;
                    if p == 0.0 {
                        set(0.0, KNOWN);
                        continue;
                    }
                    if p.abs() < tube {
                        set(p.abs(), KNOWN);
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
                        s.store(FAR, Relaxed);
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
                    set(dist, KNOWN);
                }
            });
        // The frozen nodes, from the rows that may hold one.
        self.seeds.clear();
        let (status, seeded) = (&self.status[..len], &self.seeded_rows);
        self.seeds.par_extend(
            (0..len / nx)
                .into_par_iter()
                .filter(|&row| seeded[row])
                .flat_map_iter(|row| {
                    (row * nx..(row + 1) * nx).filter(|&i| status[i].load(Relaxed) == KNOWN)
                }),
        );
        self.seeds.len()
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
