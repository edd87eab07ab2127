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
//!    fast marching (a bucket ring, which fast marching's monotone order
//!    allows; stops at the band edge, so its cost is `O(n_band)` pushes and
//!    pops, and writes the band into `phi` in place) or fast sweeping (`2^d` Gauss-Seidel orderings, repeated until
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

use crate::core::isa::{detected_isa, run_with, IsaKernel};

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

/// Mean entries per bucket of [`BucketQueue`] that fast marching aims at.
const ENTRIES_PER_BUCKET: f64 = 2.0;
/// Most buckets in the ring (bounds its width from below).
const MAX_BUCKETS: f64 = 65536.0;

/// Zero, so that eight FAR statuses read as one zero word.
const FAR: u8 = 0;
const TRIAL: u8 = 1;
const KNOWN: u8 = 2;

/// A monotone priority queue of distances `t >= 0`: a ring of buckets of
/// equal width `w` (Dial's shortest-path queue), exact inside a bucket by a
/// linear scan for the smallest key. Fast marching pops in nondecreasing
/// order and pushes only keys in `[t_last, t_last + h]` (the upwind update
/// is at least its smallest accepted neighbour, which is at most the last
/// pop, and at most that plus `h`; a key that rounding puts below the
/// current bucket goes into it), so a ring spanning more than the largest
/// key pushed above the last pop never wraps onto a live bucket. With `w`
/// chosen so that a bucket holds a few entries on average (the front's
/// size over `h`), a push is `O(1)` and a pop `O(entries per bucket)` plus
/// the empty buckets passed (`O(band / w)` in all), against `O(log n)`
/// sift moves through a binary heap and `O(bits)` moves per entry through a
/// radix heap on the distances' bits.
#[derive(Debug, Default)]
struct BucketQueue {
    /// `1 / w`.
    inv_width: f64,
    /// The ring; its length is a power of two.
    buckets: Vec<Vec<(f64, u32)>>,
    /// Absolute index of the bucket being popped.
    cur: usize,
    /// Entries queued.
    len: usize,
}

impl BucketQueue {
    /// Empties the queue for buckets of width `width` and keys at most
    /// `span` above the last pop. Cost `O(ring)`.
    fn reset(&mut self, width: f64, span: f64) {
        let need = ((span / width).ceil() as usize + 2).next_power_of_two();
        if self.buckets.len() < need {
            self.buckets.resize_with(need, Vec::new);
        }
        self.buckets.iter_mut().for_each(Vec::clear);
        (self.inv_width, self.cur, self.len) = (1.0 / width, 0, 0);
    }

    #[inline]
    fn push(&mut self, t: f64, node: usize) {
        debug_assert!(t >= 0.0);
        let b = ((t * self.inv_width) as usize).max(self.cur);
        let mask = self.buckets.len() - 1;
        debug_assert!(b - self.cur <= mask, "key {t} beyond the ring");
        self.buckets[b & mask].push((t, node as u32));
        self.len += 1;
    }

    /// The smallest key and its node (ties in no particular order).
    #[inline]
    fn pop(&mut self) -> Option<(f64, usize)> {
        if self.len == 0 {
            return None;
        }
        let mask = self.buckets.len() - 1;
        loop {
            let bucket = &mut self.buckets[self.cur & mask];
            if bucket.is_empty() {
                self.cur += 1;
                continue;
            }
            let mut best = 0;
            for (k, e) in bucket.iter().enumerate().skip(1) {
                if e.0 < bucket[best].0 {
                    best = k;
                }
            }
            let (t, node) = bucket.swap_remove(best);
            self.len -= 1;
            return Some((t, node as usize));
        }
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
    heaps: [BucketQueue; 2],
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
    /// The input, as `f64` bits; the march writes each accepted node's
    /// signed distance into it (its sign unchanged, which is all the other
    /// side reads).
    phi: &'a [AtomicU64],
    dist: &'a [AtomicU64],
    status: &'a [AtomicU8],
}

/// `phi` as atomics, to be shared by threads that write disjoint nodes and
/// read the others' signs only.
fn as_atomic(phi: &mut [f64]) -> &[AtomicU64] {
    const _: () = assert!(std::mem::align_of::<AtomicU64>() == std::mem::align_of::<f64>());
    // SAFETY: same size and (checked) alignment, and the exclusive borrow
    // of `phi` is held for the lifetime of the view.
    unsafe { &*(phi as *mut [f64] as *const [AtomicU64]) }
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
    fn phi(&self, i: usize) -> f64 {
        f64::from_bits(self.phi[i].load(Relaxed))
    }
    /// `phi_i <- sign(phi_i) d`.
    #[inline]
    fn set_phi(&self, i: usize, d: f64) {
        self.set_phi_signed(i, d, self.phi(i) >= 0.0);
    }
    /// `phi_i <- d` on the positive side, `-d` on the other (a store
    /// without the load, which would miss the cache on a large grid).
    #[inline]
    fn set_phi_signed(&self, i: usize, d: f64, positive: bool) {
        let s = if positive { d } else { -d };
        self.phi[i].store(s.to_bits(), Relaxed);
    }
    #[inline]
    fn on_side(&self, i: usize, positive: bool) -> bool {
        let p = self.phi(i);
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

    /// Stage 2 by fast marching on one side: writes the signed distance of
    /// the side's frozen and accepted nodes below the band into `phi` and
    /// returns their number. Cost: `O(n_side)` pushes and pops of the
    /// bucket ring, sequential (the queue order is inherently serial; the
    /// two sides run in parallel); two divisions per accepted node, its
    /// neighbours' coordinates follow from its own.
    fn march(&self, heap: &mut BucketQueue, seeds: &[usize], positive: bool) -> usize {
        // The side's frozen nodes take their distances. The ring's bucket
        // width: a few entries per bucket, the trial set being about as
        // large as the side's frozen front.
        let (mut front, mut top, mut inside) = (0usize, 0.0f64, 0usize);
        for &i in seeds {
            if self.on_side(i, positive) {
                let d = self.dist(i);
                front += 1;
                top = top.max(d);
                self.set_phi_signed(i, d.min(self.band), positive);
                inside += usize::from(d < self.band);
            }
        }
        let span = top + self.h;
        let width = (ENTRIES_PER_BUCKET * self.h / front.max(1) as f64).max(span / MAX_BUCKETS);
        heap.reset(width, span);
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
            if t >= self.band {
                break;
            }
            self.set_phi_signed(i, t, positive);
            inside += 1;
            self.push_neighbours(heap, i, self.shape.coords(i), dims, false);
        }
        inside
    }

    /// Updates the unaccepted axis neighbours of node `i` (coordinates `c`)
    /// from the accepted nodes and pushes those that improve (`seeding`:
    /// the FAR ones only, as the trial set's first members).
    #[inline]
    fn push_neighbours(
        &self,
        heap: &mut BucketQueue,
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
        if method == ReinitMethod::FastMarching {
            // The march writes the band into `phi` in place, so the nodes
            // it does not reach must hold `sign * band` already: one
            // branch-free pass (vectorised).
            let isa = detected_isa();
            let status = plain_status(&mut self.status[..len]);
            phi.par_chunks_mut(4096)
                .zip(status.par_chunks(4096))
                .for_each(|(p, s)| {
                    run_with(
                        isa,
                        FillFar {
                            phi: p,
                            status: s,
                            band,
                        },
                    )
                });
        }
        let phi = as_atomic(phi);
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
        if method == ReinitMethod::FastMarching {
            let (a, b) = rayon::join(
                || field.march(pos, seeds, true),
                || field.march(neg, seeds, false),
            );
            // Frozen nodes at zero belong to neither side; `phi` stays 0.
            let zeros = seeds.iter().filter(|&&i| field.phi(i) == 0.0).count();
            stats.band = a + b + zeros;
            return stats;
        }
        // Sweeping reads every neighbour's distance.
        field
            .dist
            .par_iter()
            .zip(field.status.par_iter())
            .filter(|(_, s)| s.load(Relaxed) == FAR)
            .for_each(|(d, _)| d.store(f64::INFINITY.to_bits(), Relaxed));
        let (a, b) = rayon::join(|| field.sweep(true), || field.sweep(false));
        stats.sweeps = a.max(b);
        // Write back with the input's sign, clamped at the band; parallel.
        // Cost: one pass over the grid.
        let (dist, status) = (&self.dist[..len], &self.status[..len]);
        stats.band = (0..len)
            .into_par_iter()
            .map(|i| {
                let d = match status[i].load(Relaxed) {
                    FAR => f64::INFINITY,
                    _ => f64::from_bits(dist[i].load(Relaxed)),
                };
                field.set_phi(i, d.min(band));
                usize::from(d < band)
            })
            .sum();
        stats
    }

    /// Stage 1: interface distances from the axis crossings, FAR elsewhere
    /// (their distance left unset); collects the frozen nodes in `seeds`.
    /// Parallel over grid rows. Cost: per row, one branch-free pass that
    /// tests the `2 d` axis neighbours' signs (vectorised, with the widest
    /// instruction set the CPU has), then the crossings at the nodes it
    /// flags only (the others passed over eight at a time).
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
        let isa = detected_isa();
        self.seeded_rows.resize(len / nx, false);
        self.dist[..len]
            .par_chunks(nx)
            .zip(plain_status(&mut self.status[..len]).par_chunks_mut(nx))
            .zip(self.seeded_rows.par_iter_mut())
            .enumerate()
            .for_each(|(row, ((dist, status), seeded))| {
                *seeded = false;
                let c0 = [0, row % shape.n[1], row / shape.n[1]];
                let base = row * nx;
                // Whether the row's nodes have all their axis neighbours
                // off the row in the grid.
                let inner = nx > 2
                    && c0[1] > 0
                    && c0[1] + 1 < shape.n[1]
                    && (dims == 2 || (c0[2] > 0 && c0[2] + 1 < shape.n[2]));
                if inner {
                    // FAR where every axis neighbour is strictly of the
                    // node's sign and the node is not kept; TRIAL marks
                    // the rest for the crossings below.
                    let m = nx - 2;
                    let row_at = |off: usize| &phi[off + 1..off + 1 + m];
                    let stencil = RowStencil {
                        c: row_at(base),
                        l: &phi[base..base + m],
                        r: row_at(base + 1),
                        u: row_at(base - sy),
                        d: row_at(base + sy),
                        z: (dims == 3).then(|| (row_at(base - sz), row_at(base + sz))),
                    };
                    run_with(
                        isa,
                        ClassifyRow {
                            s: &stencil,
                            tube,
                            st: &mut status[1..nx - 1],
                        },
                    );
                    status[0] = TRIAL;
                    status[nx - 1] = TRIAL;
                } else {
                    status.fill(TRIAL);
                }
                // The crossings at the TRIAL nodes, eight FAR ones skipped
                // at a time (one word compared).
                for start in (0..nx).step_by(8) {
                    let end = nx.min(start + 8);
                    let word = &status[start..end];
                    if word.len() == 8 && u64::from_ne_bytes(word.try_into().unwrap()) == 0 {
                        continue;
                    }
                    for x in start..end {
                        if status[x] == FAR {
                            continue;
                        }
                        let i = base + x;
                        let c = [x, c0[1], c0[2]];
                        let p = phi[i];
                        let mut set = |v: f64, st: u8| {
                            dist[x].store(v.to_bits(), Relaxed);
                            status[x] = st;
                        };
                        if p == 0.0 {
                            set(0.0, KNOWN);
                            *seeded = true;
                            continue;
                        }
                        if p.abs() < tube {
                            set(p.abs(), KNOWN);
                            *seeded = true;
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
                            status[x] = FAR;
                            continue;
                        }
                        let dist = if keep.is_some() {
                            // A node next to a sign change lies within a
                            // cell of the interface; a larger value (a node
                            // the caller marked far) takes the crossings'
                            // estimate.
                            if p.abs() <= h {
                                p.abs()
                            } else {
                                1.0 / inv2.sqrt()
                            }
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
                        *seeded = true;
                    }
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

/// The axis neighbours of one grid row's interior nodes, for
/// [`classify_row`]: `c` the nodes' values; `l`, `r` along x; `u`, `d`
/// along y; `z` the pair along z (3D only). All of the same length.
struct RowStencil<'a> {
    c: &'a [f64],
    l: &'a [f64],
    r: &'a [f64],
    u: &'a [f64],
    d: &'a [f64],
    z: Option<(&'a [f64], &'a [f64])>,
}

/// The interface pass's first test on a row's interior nodes: FAR where
/// every axis neighbour is strictly of the node's sign and `|phi| >= tube`
/// (the node is neither an interface node nor kept), TRIAL marks the rest
/// for the crossings. Branch-free (vectorised).
#[inline(always)]
fn classify_row(s: &RowStencil, tube: f64, st: &mut [u8]) {
    // Plain loops over equal-length slices (no closures, which would not
    // take the caller's instruction set).
    let m = st.len();
    let (c, l, r, u, d) = (&s.c[..m], &s.l[..m], &s.r[..m], &s.u[..m], &s.d[..m]);
    match s.z {
        Some((zu, zd)) => {
            let (zu, zd) = (&zu[..m], &zd[..m]);
            for x in 0..m {
                let p = c[x];
                let plain = (p * l[x] > 0.0)
                    & (p * r[x] > 0.0)
                    & (p * u[x] > 0.0)
                    & (p * d[x] > 0.0)
                    & (p * zu[x] > 0.0)
                    & (p * zd[x] > 0.0)
                    & (p.abs() >= tube);
                st[x] = if plain { FAR } else { TRIAL };
            }
        }
        None => {
            for x in 0..m {
                let p = c[x];
                let plain = (p * l[x] > 0.0)
                    & (p * r[x] > 0.0)
                    & (p * u[x] > 0.0)
                    & (p * d[x] > 0.0)
                    & (p.abs() >= tube);
                st[x] = if plain { FAR } else { TRIAL };
            }
        }
    }
}

/// The arguments of a [`classify_row`] call, for [`run_with`] (the
/// results do not depend on the instruction set: comparisons only).
struct ClassifyRow<'a> {
    s: &'a RowStencil<'a>,
    tube: f64,
    st: &'a mut [u8],
}

impl IsaKernel for ClassifyRow<'_> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        classify_row(self.s, self.tube, self.st)
    }
}

/// `phi <- sign(phi) band` at the FAR nodes, `phi` unchanged elsewhere
/// (the nodes the march does not reach). Branch-free (vectorised).
#[inline(always)]
fn fill_far(phi: &mut [f64], status: &[u8], band: f64) {
    for (p, &s) in phi.iter_mut().zip(status) {
        *p = if s == FAR { band.copysign(*p) } else { *p };
    }
}

/// The arguments of a [`fill_far`] call, for [`run_with`] (the results
/// do not depend on the instruction set: selections only).
struct FillFar<'a> {
    phi: &'a mut [f64],
    status: &'a [u8],
    band: f64,
}

impl IsaKernel for FillFar<'_> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        fill_far(self.phi, self.status, self.band)
    }
}

/// The status array as plain bytes, for the interface pass (which has it
/// to itself).
fn plain_status(status: &mut [AtomicU8]) -> &mut [u8] {
    // SAFETY: `AtomicU8` has the size, alignment and bit validity of `u8`,
    // and the exclusive borrow is held for the lifetime of the view.
    unsafe { &mut *(status as *mut [AtomicU8] as *mut [u8]) }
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

    /// With the interface values kept, a node next to a sign change that
    /// the caller marked far (`|phi| > h`) takes its crossings' distance
    /// instead: otherwise the march grows a hole of far values from it.
    #[test]
    fn kept_interface_nodes_marked_far_take_their_crossings() {
        let (n, c, r) = (129, [0.5, 0.5], 0.27);
        let h = 1.0 / (n - 1) as f64;
        let band = 8.0 * h;
        let exact = |k: usize| {
            let (x, y) = ((k % n) as f64 * h, (k / n) as f64 * h);
            (x - c[0]).hypot(y - c[1]) - r
        };
        let mut phi: Vec<f64> = (0..n * n).map(exact).collect();
        // An outside node next to the interface, marked far.
        let k = (0..n * n)
            .find(|&k| exact(k) > 0.3 * h && exact(k) < 0.7 * h)
            .unwrap();
        phi[k] = band;
        let mut re = Reinitializer::new();
        let init = InterfaceInit::Keep { tube: 0.0 };
        for method in [ReinitMethod::FastMarching, ReinitMethod::FastSweeping] {
            let mut p = phi.clone();
            re.run_with(method, init, [n, n, 1], h, band, &mut p);
            let worst = (0..n * n)
                .filter(|&j| exact(j).abs() < band - 2.0 * h)
                .map(|j| (p[j] - exact(j)).abs())
                .fold(0.0, f64::max);
            assert!(
                worst < 0.5 * h,
                "{}: largest distance error {:.3} h",
                method.name(),
                worst / h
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
