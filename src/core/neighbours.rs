//! Neighbour search by cell lists, rebuilt every step.
//!
//! [`CellList::sort`] bins the particles into cells of side at least the
//! search radius with a parallel counting sort (a fixed number of chunks,
//! each counting its particles per cell, then a prefix sum over cells and
//! chunks, then a parallel scatter), so `order` lists the particles cell by
//! cell. Permuting the particle arrays by `order` ([`CellList::permute`])
//! puts neighbours next to each other in memory; after the first step the
//! permutation is close to the identity.
//!
//! [`CellList::adopt_order`] then declares the permuted arrays sorted, so
//! no second sort is needed and the particles of consecutive cells are
//! consecutive indices. [`CellList::sort_split`] also puts, within each
//! cell, the moving particles before the static ones (walls): pairs of two
//! static particles, which no sum reads, are then left out of the lists.
//!
//! [`NeighbourList::build`] then writes, for each particle, the indices of
//! the particles within the radius (compressed rows: `start`, `idx`),
//! scanning the `(2 reach + 1)^D` cells around it (cells of side `radius /
//! reach`, [`CellList::with_reach`]) as runs of consecutive cells along
//! axis 0. Axes may be periodic (minimum-image distances). Particles
//! outside the grid are clamped into its edge cells (the solver's guard
//! reports them).
//!
//! Cost: `sort` is O(N + C) for C cells; `build` is one pass of about 6.4
//! (reach 1) or 3.7 (reach 2) distance evaluations per pair in 3D, and a
//! copy. Nothing is allocated once the arrays have reached their size.

use crate::core::parallel::{light_chunks_min_len, DisjointWrites, LIGHT_PASS_MIN_LEN};
use rayon::prelude::*;

/// Chunks of the counting sort: fixed, so that the order is deterministic
/// whatever the number of threads. Few, because the prefix sum is serial
/// over `CHUNKS` times the cells (a fine grid has many, mostly empty).
const CHUNKS: usize = 2;

/// A uniform grid of cells over a box, periodic along chosen axes.
#[derive(Debug, Clone)]
pub struct CellList<const D: usize> {
    lo: [f64; D],
    len: [f64; D],
    n: [usize; D],
    cell: [f64; D],
    periodic: [bool; D],
    cell_of: Vec<u32>,
    counts: Vec<u32>,
    cell_start: Vec<u32>,
    order: Vec<u32>,
    scratch_cells: Vec<u32>,
    /// Whether the last sort split every cell into its moving particles
    /// and then its static ones ([`CellList::sort_split`]): `cell_of`
    /// then holds `2 cell + static`, and `cell_start` has `2 C + 1` entries.
    split: bool,
    /// Whether `order` is the identity (the arrays were permuted into cell
    /// order by [`CellList::adopt_order`]): candidates are then index ranges.
    identity: bool,
    /// Cells searched on each side: cells are at least `radius / reach`.
    reach: usize,
}

/// Largest [`CellList::with_reach`].
pub const MAX_REACH: usize = 3;

impl<const D: usize> CellList<D> {
    /// A grid over `[lo, hi]` with cells of side at least `radius`.
    /// Periodic axes need at least 3 cells (so that no cell is visited twice).
    pub fn new(
        lo: [f64; D],
        hi: [f64; D],
        radius: f64,
        periodic: [bool; D],
    ) -> Result<Self, String> {
        Self::with_reach(lo, hi, radius, periodic, 1)
    }

    /// As [`CellList::new`] with cells of side at least `radius / reach`,
    /// searched `reach` cells on each side (`1..=MAX_REACH`): finer cells
    /// follow the search sphere more closely. In 3D a search visits
    /// `(2 reach + 1)^3 / reach^3` cubes of the radius, 27 at reach 1 and
    /// 15.6 at reach 2, against a sphere of 4.19: 6.4 and 3.7 candidates
    /// per neighbour. Periodic axes need at least `2 reach + 1` cells.
    pub fn with_reach(
        lo: [f64; D],
        hi: [f64; D],
        radius: f64,
        periodic: [bool; D],
        reach: usize,
    ) -> Result<Self, String> {
        if !(1..=MAX_REACH).contains(&reach) {
            return Err(format!("reach must be in 1..={MAX_REACH}, got {reach}"));
        }
        let mut c = CellList {
            lo,
            len: [1.0; D],
            n: [1; D],
            cell: [1.0; D],
            periodic,
            cell_of: Vec::new(),
            counts: Vec::new(),
            cell_start: Vec::new(),
            order: Vec::new(),
            scratch_cells: Vec::new(),
            split: false,
            identity: false,
            reach,
        };
        c.reshape(lo, hi, radius)?;
        Ok(c)
    }

    /// Changes the box and cell size, keeping the buffers (no allocation
    /// unless the grid grows).
    pub fn reshape(&mut self, lo: [f64; D], hi: [f64; D], radius: f64) -> Result<(), String> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(format!("search radius must be > 0, got {radius}"));
        }
        let mut n = [1usize; D];
        let mut cell = [radius; D];
        let mut len = [0.0; D];
        let side = radius / self.reach as f64;
        let min_cells = 2 * self.reach + 1;
        for a in 0..D {
            len[a] = hi[a] - lo[a];
            if !(len[a].is_finite() && len[a] > 0.0) {
                return Err(format!("box axis {a} is empty: [{}, {}]", lo[a], hi[a]));
            }
            n[a] = ((len[a] / side).floor() as usize).max(1);
            if self.periodic[a] && n[a] < min_cells {
                return Err(format!(
                    "periodic axis {a} of length {} needs at least {min_cells} cells of {side}",
                    len[a]
                ));
            }
            cell[a] = len[a] / n[a] as f64;
        }
        let total = n.iter().try_fold(1usize, |acc, &k| acc.checked_mul(k));
        match total {
            Some(t) if t <= 1 << 28 => {}
            _ => return Err(format!("grid of {n:?} cells is too many")),
        }
        self.lo = lo;
        self.len = len;
        self.n = n;
        self.cell = cell;
        Ok(())
    }

    /// Number of cells.
    pub fn n_cells(&self) -> usize {
        self.n.iter().product()
    }

    /// Particle indices sorted by cell (valid after [`CellList::sort`]).
    pub fn order(&self) -> &[u32] {
        &self.order
    }

    /// The displacement `a - b` with the minimum-image convention on periodic axes.
    #[inline]
    pub fn delta(&self, a: &[f64; D], b: &[f64; D]) -> [f64; D] {
        let mut d = [0.0; D];
        for k in 0..D {
            let mut x = a[k] - b[k];
            if self.periodic[k] {
                let l = self.len[k];
                if x > 0.5 * l {
                    x -= l;
                } else if x < -0.5 * l {
                    x += l;
                }
            }
            d[k] = x;
        }
        d
    }

    #[inline]
    fn coords(&self, p: &[f64; D]) -> [usize; D] {
        let mut c = [0usize; D];
        for a in 0..D {
            let mut x = p[a] - self.lo[a];
            if self.periodic[a] {
                x = x.rem_euclid(self.len[a]);
            }
            // The saturating cast is the floor at and above 0, and 0
            // below it and for NaN (no call to `floor`).
            c[a] = ((x / self.cell[a]) as usize).min(self.n[a] - 1);
        }
        c
    }

    #[inline]
    fn linear(&self, c: &[usize; D]) -> usize {
        let mut l = 0;
        for a in (0..D).rev() {
            l = l * self.n[a] + c[a];
        }
        l
    }

    /// Bins the particles at `pos` (one array per axis) by cell: a parallel
    /// counting sort. Cost O(N + CHUNKS C).
    pub fn sort(&mut self, pos: &[Vec<f64>; D]) {
        self.sort_keys(std::array::from_fn(|a| &pos[a][..]), None);
    }

    /// As [`CellList::sort`] on position slices (e.g. the moving segment
    /// of longer arrays).
    pub fn sort_slices(&mut self, pos: [&[f64]; D]) {
        self.sort_keys(pos, None);
    }

    /// As [`CellList::sort`], and within every cell the moving particles
    /// (`fixed[i] == 0`) first, then the static ones: for particles that
    /// need no pairs among themselves (e.g. wall particles whose values all
    /// come from the fluid). [`NeighbourList::build`] then leaves out the
    /// pairs of two static particles, and the rows of static particles
    /// scan only the moving particles of their cells. Cost O(N + 2 CHUNKS C).
    pub fn sort_split(&mut self, pos: &[Vec<f64>; D], fixed: &[u32]) {
        self.sort_keys(std::array::from_fn(|a| &pos[a][..]), Some(fixed));
    }

    fn sort_keys(&mut self, pos: [&[f64]; D], fixed: Option<&[u32]>) {
        let np = pos[0].len();
        self.split = fixed.is_some();
        let nc = self.n_cells() << self.split as usize;
        self.cell_of.resize(np, 0);
        {
            let mut cell_of = std::mem::take(&mut self.cell_of);
            let me = &*self;
            cell_of
                .par_iter_mut()
                .enumerate()
                .with_min_len(LIGHT_PASS_MIN_LEN / 4)
                .for_each(|(i, c)| {
                    let p: [f64; D] = std::array::from_fn(|a| pos[a][i]);
                    let l = me.linear(&me.coords(&p)) as u32;
                    *c = match fixed {
                        Some(f) => 2 * l + (f[i] != 0) as u32,
                        None => l,
                    };
                });
            self.cell_of = cell_of;
        }
        let chunk = np.div_ceil(CHUNKS).max(1);
        self.counts.clear();
        self.counts.resize(CHUNKS * nc, 0);
        let cell_of = &self.cell_of;
        let min_len = light_chunks_min_len(np, CHUNKS);
        self.counts
            .par_chunks_mut(nc)
            .enumerate()
            .with_min_len(min_len)
            .for_each(|(k, counts)| {
                let lo = (k * chunk).min(np);
                let hi = ((k + 1) * chunk).min(np);
                for &c in &cell_of[lo..hi] {
                    counts[c as usize] += 1;
                }
            });
        // Exclusive prefix sum in (cell, chunk) order: counts become offsets.
        self.cell_start.resize(nc + 1, 0);
        let mut acc = 0u32;
        for c in 0..nc {
            self.cell_start[c] = acc;
            for k in 0..CHUNKS {
                let v = self.counts[k * nc + c];
                self.counts[k * nc + c] = acc;
                acc += v;
            }
        }
        self.cell_start[nc] = acc;
        self.order.resize(np, 0);
        let out = DisjointWrites::new(&mut self.order);
        self.counts
            .par_chunks_mut(nc)
            .enumerate()
            .with_min_len(min_len)
            .for_each(|(k, offsets)| {
                let lo = (k * chunk).min(np);
                let hi = ((k + 1) * chunk).min(np);
                for (i, &c) in cell_of.iter().enumerate().take(hi).skip(lo) {
                    let c = c as usize;
                    // SAFETY: each (chunk, cell) owns the disjoint range
                    // [offsets[c], offsets[c] + its count) of `order`.
                    unsafe { out.write(offsets[c] as usize, i as u32) };
                    offsets[c] += 1;
                }
            });
        self.identity = false;
    }

    /// Declares that every particle array has been permuted by `order`
    /// ([`CellList::permute`]): particle `k` is now the `k`-th in cell
    /// order, so the cells stay valid for the permuted positions without a
    /// second sort, and `order` becomes the identity (candidates are then
    /// contiguous index ranges). Cost O(N).
    pub fn adopt_order(&mut self) {
        let np = self.order.len();
        self.scratch_cells.resize(np, 0);
        let (order, cell_of) = (&self.order, &self.cell_of);
        self.scratch_cells
            .par_iter_mut()
            .zip(order.par_iter())
            .with_min_len(LIGHT_PASS_MIN_LEN)
            .for_each(|(s, &o)| *s = cell_of[o as usize]);
        std::mem::swap(&mut self.cell_of, &mut self.scratch_cells);
        self.order
            .par_iter_mut()
            .enumerate()
            .with_min_len(LIGHT_PASS_MIN_LEN)
            .for_each(|(k, o)| *o = k as u32);
        self.identity = true;
    }

    /// The cell coordinates of linear cell index `l`.
    #[inline]
    fn unlinear(&self, mut l: usize) -> [usize; D] {
        let mut c = [0usize; D];
        for (ca, &na) in c.iter_mut().zip(&self.n) {
            *ca = l % na;
            l /= na;
        }
        c
    }

    /// Calls `f(lo, hi)` for the runs `order[lo..hi]` of particles in the
    /// `(2 reach + 1)^D` cells around cell `cell`, in the order of
    /// [`CellList::for_each_candidate`]: the cells consecutive along axis 0
    /// are consecutive in `order`, so there are `(2 reach + 1)^(D-1)` runs
    /// (more where a periodic axis 0 wraps). With a split sort,
    /// `only_moving` restricts the runs to the moving particles of each
    /// cell (one run per cell).
    #[inline]
    fn for_each_run(&self, cell: usize, only_moving: bool, mut f: impl FnMut(usize, usize)) {
        let c = self.unlinear(cell);
        let r = self.reach as i64;
        let width = 2 * self.reach + 1;
        let rows = width.pow(D as u32 - 1);
        let n0 = self.n[0] as i64;
        // Spans of axis 0: one (clipped) span, or single cells where a
        // periodic axis wraps.
        let mut spans = [(0usize, 0usize); 2 * MAX_REACH + 1];
        let n_spans = {
            let (lo, hi) = (c[0] as i64 - r, c[0] as i64 + r);
            if self.periodic[0] && (lo < 0 || hi >= n0) {
                for (s, k) in spans.iter_mut().zip(lo..=hi) {
                    let k = k.rem_euclid(n0) as usize;
                    *s = (k, k);
                }
                width
            } else {
                spans[0] = (lo.max(0) as usize, hi.min(n0 - 1) as usize);
                1
            }
        };
        'rows: for m in 0..rows {
            let mut mm = m;
            let mut nc = c;
            for a in 1..D {
                let off = (mm % width) as i64 - r;
                mm /= width;
                let mut k = c[a] as i64 + off;
                let n = self.n[a] as i64;
                if self.periodic[a] {
                    k = k.rem_euclid(n);
                } else if k < 0 || k >= n {
                    continue 'rows;
                }
                nc[a] = k as usize;
            }
            for &(lo, hi) in &spans[..n_spans] {
                nc[0] = lo;
                let l_lo = self.linear(&nc);
                let l_hi = l_lo + (hi - lo);
                if !self.split {
                    let (a, b) = (self.cell_start[l_lo], self.cell_start[l_hi + 1]);
                    if b > a {
                        f(a as usize, b as usize);
                    }
                } else if !only_moving {
                    let (a, b) = (self.cell_start[2 * l_lo], self.cell_start[2 * l_hi + 2]);
                    if b > a {
                        f(a as usize, b as usize);
                    }
                } else {
                    for l in l_lo..=l_hi {
                        let (a, b) = (self.cell_start[2 * l], self.cell_start[2 * l + 1]);
                        if b > a {
                            f(a as usize, b as usize);
                        }
                    }
                }
            }
        }
    }

    /// Applies the sort to one particle array: `field[k] <- field[order[k]]`,
    /// through `scratch` (resized, not reallocated once big enough).
    pub fn permute<T: Copy + Default + Send + Sync>(
        &self,
        field: &mut Vec<T>,
        scratch: &mut Vec<T>,
    ) {
        scratch.resize(field.len(), T::default());
        scratch
            .par_iter_mut()
            .zip(self.order.par_iter())
            .with_min_len(LIGHT_PASS_MIN_LEN)
            .for_each(|(s, &o)| *s = field[o as usize]);
        std::mem::swap(field, scratch);
    }

    /// As [`CellList::permute`] on the first `order().len()` entries of
    /// `field` (the sorted segment; the rest is left alone). Cost: one
    /// gather and one copy of the segment.
    pub fn permute_prefix<T: Copy + Default + Send + Sync>(
        &self,
        field: &mut [T],
        scratch: &mut Vec<T>,
    ) {
        let n = self.order.len();
        scratch.resize(n, T::default());
        scratch
            .par_iter_mut()
            .zip(self.order.par_iter())
            .with_min_len(LIGHT_PASS_MIN_LEN)
            .for_each(|(s, &o)| *s = field[o as usize]);
        field[..n]
            .par_chunks_mut(4096)
            .zip(scratch.par_chunks(4096))
            .with_min_len(LIGHT_PASS_MIN_LEN / 4096)
            .for_each(|(f, s)| f.copy_from_slice(s));
    }

    /// The cell of particle `i` after [`CellList::sort`] and
    /// [`CellList::adopt_order`] (linear index, unsplit sort).
    #[inline]
    pub fn sorted_cell(&self, i: usize) -> usize {
        self.cell_of[i] as usize
    }

    /// Whether the arrays are in cell order ([`CellList::adopt_order`]).
    pub fn is_identity(&self) -> bool {
        self.identity
    }

    /// Whether any axis is periodic.
    pub fn any_periodic(&self) -> bool {
        self.periodic.iter().any(|&p| p)
    }

    /// Calls `f(lo, hi)` for the runs of consecutive particle indices (in
    /// cell order, after [`CellList::adopt_order`]) in the `(2 reach +
    /// 1)^D` cells around cell `cell` (a [`CellList::sorted_cell`] of this
    /// list or of one on the same grid). Unsplit sorts only.
    #[inline]
    pub fn for_each_cell_run(&self, cell: usize, f: impl FnMut(usize, usize)) {
        debug_assert!(!self.split && self.identity);
        self.for_each_run(cell, false, f);
    }

    /// Calls `f(j)` for every particle `j` in the `(2 reach + 1)^D` cells
    /// around `p`.
    #[inline]
    pub fn for_each_candidate(&self, p: &[f64; D], mut f: impl FnMut(usize)) {
        let cell = self.linear(&self.coords(p));
        self.for_each_run(cell, false, |lo, hi| {
            for &j in &self.order[lo..hi] {
                f(j as usize);
            }
        });
    }
}

/// Particles per task of [`NeighbourList::build`]: fixed, so that the
/// lists do not depend on the number of threads.
const BUILD_CHUNK: usize = 512;

/// Calls `f(j, |p - x_j|^2)` for the candidates `j` in `lo..hi`, in order
/// (plain differences: no minimum image). The squared distances of blocks
/// of 16 consecutive candidates come from one vectorisable loop per axis,
/// then `f` selects. Cost: `3 D` flops per candidate, no allocation.
#[inline]
pub fn run_distances<const D: usize>(
    p: &[f64; D],
    pos: &[Vec<f64>; D],
    lo: usize,
    hi: usize,
    mut f: impl FnMut(usize, f64),
) {
    const BLOCK: usize = 16;
    let mut r2 = [0.0f64; BLOCK];
    let mut j0 = lo;
    while j0 < hi {
        let len = (hi - j0).min(BLOCK);
        r2[..len].fill(0.0);
        for (a, &pa) in p.iter().enumerate() {
            let q = &pos[a][j0..j0 + len];
            for (r, &q) in r2[..len].iter_mut().zip(q) {
                let x = pa - q;
                *r += x * x;
            }
        }
        for (t, &r) in r2[..len].iter().enumerate() {
            f(j0 + t, r);
        }
        j0 += len;
    }
}

/// For each particle, the indices of the others within a radius
/// (compressed rows).
#[derive(Debug, Clone, Default)]
pub struct NeighbourList {
    start: Vec<u32>,
    idx: Vec<u32>,
    /// One buffer per chunk of particles, kept between builds.
    chunks: Vec<Vec<u32>>,
    /// The candidate runs of each chunk's current cell, kept between builds.
    runs: Vec<Vec<(u32, u32)>>,
}

impl NeighbourList {
    /// The neighbours of particle `i` (itself excluded).
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.idx[self.start[i] as usize..self.start[i + 1] as usize]
    }

    /// The row offsets: the neighbours of `i` are entries
    /// `start[i]..start[i + 1]` of [`NeighbourList::indices`].
    pub fn starts(&self) -> &[u32] {
        &self.start
    }

    /// All the rows, concatenated.
    pub fn indices(&self) -> &[u32] {
        &self.idx
    }

    /// Total number of pairs (each counted from both sides).
    pub fn n_pairs(&self) -> usize {
        self.idx.len()
    }

    /// Rebuilds the lists of the particles at `pos` within `radius`, using
    /// `cells` sorted on the same positions (after a split sort, without
    /// the pairs of two static particles).
    pub fn build<const D: usize>(&mut self, cells: &CellList<D>, pos: &[Vec<f64>; D], radius: f64) {
        let rr = radius * radius;
        self.build_impl(cells, pos, Some(rr), |_, _, r2| r2 < rr);
    }

    /// As [`NeighbourList::build`] with a radius per particle: `i` and `j`
    /// are neighbours when `r_ij < max(radius(i), radius(j))` (symmetric).
    /// The cells must be at least as large as the largest radius.
    pub fn build_with<const D: usize, R>(
        &mut self,
        cells: &CellList<D>,
        pos: &[Vec<f64>; D],
        radius: R,
    ) where
        R: Fn(usize) -> f64 + Sync,
    {
        self.build_impl(cells, pos, None, |i, j, r2| {
            let rr = radius(i).max(radius(j));
            r2 < rr * rr
        });
    }

    /// One pass: each chunk of [`BUILD_CHUNK`] particles scans, particle by
    /// particle, the runs of its `(2 reach + 1)^D` surrounding cells
    /// (contiguous positions once the arrays are in cell order; computed
    /// once per cell and kind) into its own buffer and counts; a prefix sum
    /// places the chunks, which are then copied into `idx` in parallel.
    /// Cost: about `(2 reach + 1)^D / (reach^D sphere volume)` distance
    /// evaluations per pair (6.4 in 3D at reach 1, 3.7 at reach 2), then
    /// one 4-byte copy per pair. No allocation once the buffers have
    /// reached their size.
    fn build_impl<const D: usize>(
        &mut self,
        cells: &CellList<D>,
        pos: &[Vec<f64>; D],
        fixed_rr: Option<f64>,
        keep: impl Fn(usize, usize, f64) -> bool + Sync,
    ) {
        let np = pos[0].len();
        let n_chunks = np.div_ceil(BUILD_CHUNK);
        if self.chunks.len() < n_chunks {
            self.chunks.resize_with(n_chunks, Vec::new);
        }
        self.start.resize(np + 1, 0);
        self.start[0] = 0;
        let periodic = cells.periodic.iter().any(|&p| p);
        let identity = cells.identity && cells.order.len() == np;
        if self.runs.len() < n_chunks {
            self.runs.resize_with(n_chunks, Vec::new);
        }
        self.start[1..]
            .par_chunks_mut(BUILD_CHUNK)
            .zip(self.chunks[..n_chunks].par_iter_mut())
            .zip(self.runs[..n_chunks].par_iter_mut())
            .enumerate()
            .for_each(|(c, ((counts, buf), runs))| {
                buf.clear();
                // The runs of the last key: consecutive particles mostly
                // share their cell (and kind), and then their runs.
                let mut last_key = usize::MAX;
                let first = c * BUILD_CHUNK;
                for (o, n) in counts.iter_mut().enumerate() {
                    let i = first + o;
                    let p: [f64; D] = std::array::from_fn(|a| pos[a][i]);
                    // The sort's cell of particle i (permuted with it), and
                    // whether it is static (split sort).
                    let key = cells.cell_of[i] as usize;
                    if key != last_key {
                        let (cell, fixed) = if cells.split {
                            (key >> 1, key & 1 == 1)
                        } else {
                            (key, false)
                        };
                        runs.clear();
                        cells.for_each_run(cell, fixed, |lo, hi| runs.push((lo as u32, hi as u32)));
                        last_key = key;
                    }
                    let before = buf.len();
                    if let (true, false, Some(rr)) = (identity, periodic, fixed_rr) {
                        // The common case (arrays in cell order, no periodic
                        // axis, one radius).
                        for &(lo, hi) in runs.iter() {
                            run_distances(&p, pos, lo as usize, hi as usize, |j, r| {
                                if r < rr && j != i {
                                    buf.push(j as u32);
                                }
                            });
                        }
                        *n = (buf.len() - before) as u32;
                        continue;
                    }
                    let mut test = |j: usize| {
                        if j == i {
                            return;
                        }
                        let r2 = if periodic {
                            let q: [f64; D] = std::array::from_fn(|a| pos[a][j]);
                            cells.delta(&p, &q).iter().map(|x| x * x).sum::<f64>()
                        } else {
                            let mut r2 = 0.0;
                            for a in 0..D {
                                let x = p[a] - pos[a][j];
                                r2 += x * x;
                            }
                            r2
                        };
                        if keep(i, j, r2) {
                            buf.push(j as u32);
                        }
                    };
                    for &(lo, hi) in runs.iter() {
                        let (lo, hi) = (lo as usize, hi as usize);
                        if identity {
                            for j in lo..hi {
                                test(j);
                            }
                        } else {
                            for &j in &cells.order[lo..hi] {
                                test(j as usize);
                            }
                        }
                    }
                    *n = (buf.len() - before) as u32;
                }
            });
        for i in 0..np {
            self.start[i + 1] += self.start[i];
        }
        self.idx.resize(self.start[np] as usize, 0);
        let out = DisjointWrites::new(&mut self.idx);
        let start = &self.start;
        self.chunks[..n_chunks]
            .par_iter()
            .enumerate()
            .for_each(|(c, buf)| {
                let at = start[c * BUILD_CHUNK] as usize;
                for (k, &j) in buf.iter().enumerate() {
                    // SAFETY: chunk c owns [start[first], start[first + len]).
                    unsafe { out.write(at + k, j) };
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct SplitMix64(u64);
    impl SplitMix64 {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn brute<const D: usize>(
        cells: &CellList<D>,
        pos: &[Vec<f64>; D],
        r: f64,
        i: usize,
    ) -> Vec<u32> {
        let p: [f64; D] = std::array::from_fn(|a| pos[a][i]);
        (0..pos[0].len())
            .filter(|&j| {
                let q: [f64; D] = std::array::from_fn(|a| pos[a][j]);
                j != i && cells.delta(&p, &q).iter().map(|x| x * x).sum::<f64>() < r * r
            })
            .map(|j| j as u32)
            .collect()
    }

    fn check<const D: usize>(pos: [Vec<f64>; D], r: f64, periodic: [bool; D], what: &str) {
        for reach in 1..=MAX_REACH {
            check_reach(
                pos.clone(),
                r,
                periodic,
                reach,
                &format!("{what}, reach {reach}"),
            );
        }
    }

    fn check_reach<const D: usize>(
        pos: [Vec<f64>; D],
        r: f64,
        periodic: [bool; D],
        reach: usize,
        what: &str,
    ) {
        let mut cells = CellList::<D>::with_reach([0.0; D], [1.0; D], r, periodic, reach).unwrap();
        cells.sort(&pos);
        // The order is a permutation listing cells in order.
        let mut seen = cells.order().to_vec();
        seen.sort_unstable();
        assert!(
            seen.iter().enumerate().all(|(k, &i)| k == i as usize),
            "{what}: not a permutation"
        );
        let mut nl = NeighbourList::default();
        nl.build(&cells, &pos, r);
        let mut pairs = 0;
        for i in 0..pos[0].len() {
            let mut got = nl.of(i).to_vec();
            got.sort_unstable();
            let want = brute(&cells, &pos, r, i);
            pairs += want.len();
            assert_eq!(
                got, want,
                "{what}: neighbours of particle {i} differ from brute force"
            );
        }
        assert!(
            pairs > pos[0].len(),
            "{what}: only {pairs} pairs, the test is vacuous"
        );
        // The candidates of a point hold its neighbours, each once.
        for i in (0..pos[0].len()).step_by(7) {
            let p: [f64; D] = std::array::from_fn(|a| pos[a][i]);
            let mut cand = Vec::new();
            cells.for_each_candidate(&p, |j| cand.push(j as u32));
            let mut unique = cand.clone();
            unique.sort_unstable();
            unique.dedup();
            assert_eq!(unique.len(), cand.len(), "{what}: a candidate twice");
            let missing = brute(&cells, &pos, r, i)
                .into_iter()
                .find(|j| unique.binary_search(j).is_err());
            assert_eq!(missing, None, "{what}: neighbour of {i} not a candidate");
        }
        // Reordering by cell keeps the neighbour sets (as sets of ids).
        let mut moved = pos.clone();
        let mut ids: Vec<u32> = (0..pos[0].len() as u32).collect();
        let (mut s, mut su) = (Vec::new(), Vec::new());
        for m in moved.iter_mut() {
            cells.permute(m, &mut s);
        }
        cells.permute(&mut ids, &mut su);
        let fresh = CellList::<D>::new([0.0; D], [1.0; D], r, periodic).unwrap();
        let compare = |nl: &NeighbourList, how: &str| {
            for k in 0..ids.len() {
                let mut got: Vec<u32> = nl.of(k).iter().map(|&j| ids[j as usize]).collect();
                got.sort_unstable();
                assert_eq!(
                    got,
                    brute(&fresh, &pos, r, ids[k] as usize),
                    "{what}, {how}: neighbours of particle {k} differ from brute force"
                );
            }
        };
        // Without a second sort: the cells adopt the permuted order.
        cells.adopt_order();
        assert!(cells
            .order()
            .iter()
            .enumerate()
            .all(|(k, &o)| o as usize == k));
        nl.build(&cells, &moved, r);
        compare(&nl, "adopted order");
        // A fresh sort of the permuted arrays gives the same lists.
        let adopted = nl.clone();
        cells.sort(&moved);
        nl.build(&cells, &moved, r);
        compare(&nl, "sorted again");
        assert_eq!(
            adopted.indices(),
            nl.indices(),
            "{what}: adopted and re-sorted lists differ"
        );
        assert_eq!(adopted.starts(), nl.starts());
    }

    #[test]
    fn random_particles_match_brute_force() {
        let mut rng = SplitMix64(42);
        let n = 1500;
        let p2: [Vec<f64>; 2] = std::array::from_fn(|_| (0..n).map(|_| rng.next()).collect());
        check(p2.clone(), 0.05, [false, false], "2D random");
        check(p2, 0.07, [true, false], "2D random, periodic x");
        let p3: [Vec<f64>; 3] = std::array::from_fn(|_| (0..n).map(|_| rng.next()).collect());
        check(p3.clone(), 0.12, [false; 3], "3D random");
        check(p3, 0.15, [true; 3], "3D random, periodic");
        let p1: [Vec<f64>; 1] = [(0..n).map(|_| rng.next()).collect()];
        check(p1, 0.003, [false], "1D random");
    }

    #[test]
    fn split_sort_leaves_out_static_pairs() {
        // Two species, no pairs within the static one (3D, one periodic
        // axis), on arrays permuted into cell order and on unsorted ones.
        let mut rng = SplitMix64(11);
        let n = 1400;
        let pos0: [Vec<f64>; 3] = std::array::from_fn(|_| (0..n).map(|_| rng.next()).collect());
        let kind0: Vec<u32> = (0..n).map(|k| (k % 3 != 0) as u32).collect();
        let r = 0.13;
        for permuted in [false, true] {
            let (mut pos, mut kind) = (pos0.clone(), kind0.clone());
            let mut cells =
                CellList::<3>::with_reach([0.0; 3], [1.0; 3], r, [false, false, true], 2).unwrap();
            cells.sort_split(&pos, &kind);
            if permuted {
                let (mut s, mut su) = (Vec::new(), Vec::new());
                for p in pos.iter_mut() {
                    cells.permute(p, &mut s);
                }
                cells.permute(&mut kind, &mut su);
                cells.adopt_order();
                // Within each cell the moving particles come first.
                let mut moving_after_static = 0;
                for k in 1..n {
                    if kind[k] == 0 && kind[k - 1] == 1 {
                        moving_after_static += 1;
                    }
                }
                assert!(moving_after_static < cells.n_cells());
            }
            let mut nl = NeighbourList::default();
            nl.build(&cells, &pos, r);
            let (mut pairs, mut kept) = (0, 0);
            for i in 0..n {
                let mut all = brute(&cells, &pos, r, i);
                pairs += all.len();
                all.retain(|&j| kind[i] == 0 || kind[j as usize] == 0);
                kept += all.len();
                let mut got = nl.of(i).to_vec();
                got.sort_unstable();
                assert_eq!(got, all, "particle {i}, permuted {permuted}");
            }
            assert!(kept > n && kept < pairs, "{kept} of {pairs} pairs kept");
        }
    }

    #[test]
    fn variable_radii_match_brute_force() {
        // r_ij < max(r_i, r_j), unsorted arrays (order not the identity).
        let mut rng = SplitMix64(3);
        let n = 1100;
        let pos: [Vec<f64>; 2] = std::array::from_fn(|_| (0..n).map(|_| rng.next()).collect());
        let radius: Vec<f64> = (0..n).map(|_| 0.02 + 0.04 * rng.next()).collect();
        let mut cells = CellList::<2>::new([0.0; 2], [1.0; 2], 0.06, [false, true]).unwrap();
        cells.sort(&pos);
        let mut nl = NeighbourList::default();
        nl.build_with(&cells, &pos, |i| radius[i]);
        let mut pairs = 0;
        for i in 0..n {
            let p = [pos[0][i], pos[1][i]];
            let want: Vec<u32> = (0..n)
                .filter(|&j| {
                    let d = cells.delta(&p, &[pos[0][j], pos[1][j]]);
                    let rr = radius[i].max(radius[j]);
                    j != i && d[0] * d[0] + d[1] * d[1] < rr * rr
                })
                .map(|j| j as u32)
                .collect();
            let mut got = nl.of(i).to_vec();
            got.sort_unstable();
            pairs += want.len();
            assert_eq!(got, want, "particle {i}");
        }
        assert!(pairs > n, "only {pairs} pairs");
    }

    #[test]
    fn clustered_particles_match_brute_force() {
        // Most particles in one small blob (many per cell), the rest sparse,
        // some outside the box (clamped into edge cells).
        let mut rng = SplitMix64(7);
        let n = 1200;
        let mut x = Vec::new();
        let mut y = Vec::new();
        for k in 0..n {
            if k % 5 == 0 {
                x.push(rng.next() * 1.2 - 0.1);
                y.push(rng.next() * 1.2 - 0.1);
            } else {
                x.push(0.3 + 0.05 * rng.next());
                y.push(0.6 + 0.05 * rng.next());
            }
        }
        check([x, y], 0.04, [false, false], "2D clustered");
    }
}
