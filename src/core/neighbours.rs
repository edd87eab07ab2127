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
//! [`NeighbourList::build`] then writes, for each particle, the indices of
//! the particles within the radius (compressed rows: `start`, `idx`),
//! scanning the `3^D` cells around it. Axes may be periodic (minimum-image
//! distances). Particles outside the grid are clamped into its edge cells
//! (the solver's guard reports them).
//!
//! Cost: `sort` is O(N + C) for C cells; `build` is O(N k 3^D / (cell
//! volume / search volume)) distance evaluations, two passes (count, fill).
//! Nothing is allocated once the arrays have reached their size.

use rayon::prelude::*;

/// Chunks of the counting sort: fixed, so that the order is deterministic
/// whatever the number of threads.
const CHUNKS: usize = 8;

/// A raw pointer that may be shared across the sort's and the fill's
/// threads, which write disjoint entries.
#[derive(Clone, Copy)]
struct SharedMut(*mut u32);
// SAFETY: used only to write disjoint indices from different threads.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// # Safety
    /// `i` is in bounds and no other thread writes entry `i`.
    #[inline]
    unsafe fn write(self, i: usize, v: u32) {
        unsafe { *self.0.add(i) = v }
    }
}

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
}

impl<const D: usize> CellList<D> {
    /// A grid over `[lo, hi]` with cells of side at least `radius`.
    /// Periodic axes need at least 3 cells (so that no cell is visited twice).
    pub fn new(
        lo: [f64; D],
        hi: [f64; D],
        radius: f64,
        periodic: [bool; D],
    ) -> Result<Self, String> {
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
        for a in 0..D {
            len[a] = hi[a] - lo[a];
            if !(len[a].is_finite() && len[a] > 0.0) {
                return Err(format!("box axis {a} is empty: [{}, {}]", lo[a], hi[a]));
            }
            n[a] = ((len[a] / radius).floor() as usize).max(1);
            if self.periodic[a] && n[a] < 3 {
                return Err(format!(
                    "periodic axis {a} of length {} needs at least 3 cells of {radius}",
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
            let k = (x / self.cell[a]).floor();
            c[a] = if k.is_nan() || k < 0.0 {
                0
            } else {
                (k as usize).min(self.n[a] - 1)
            };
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
        let np = pos[0].len();
        let nc = self.n_cells();
        self.cell_of.resize(np, 0);
        {
            let mut cell_of = std::mem::take(&mut self.cell_of);
            let me = &*self;
            cell_of.par_iter_mut().enumerate().for_each(|(i, c)| {
                let p: [f64; D] = std::array::from_fn(|a| pos[a][i]);
                *c = me.linear(&me.coords(&p)) as u32;
            });
            self.cell_of = cell_of;
        }
        let chunk = np.div_ceil(CHUNKS).max(1);
        self.counts.clear();
        self.counts.resize(CHUNKS * nc, 0);
        let cell_of = &self.cell_of;
        self.counts
            .par_chunks_mut(nc)
            .enumerate()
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
        let out = SharedMut(self.order.as_mut_ptr());
        self.counts
            .par_chunks_mut(nc)
            .enumerate()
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
    }

    /// Applies the sort to one particle array: `field[k] <- field[order[k]]`,
    /// through `scratch` (resized, not reallocated once big enough).
    pub fn permute(&self, field: &mut Vec<f64>, scratch: &mut Vec<f64>) {
        scratch.resize(field.len(), 0.0);
        scratch
            .par_iter_mut()
            .zip(self.order.par_iter())
            .for_each(|(s, &o)| *s = field[o as usize]);
        std::mem::swap(field, scratch);
    }

    /// As [`CellList::permute`], for integer arrays.
    pub fn permute_u32(&self, field: &mut Vec<u32>, scratch: &mut Vec<u32>) {
        scratch.resize(field.len(), 0);
        scratch
            .par_iter_mut()
            .zip(self.order.par_iter())
            .for_each(|(s, &o)| *s = field[o as usize]);
        std::mem::swap(field, scratch);
    }

    /// Calls `f(j)` for every particle `j` in the cells around `p`.
    #[inline]
    pub fn for_each_candidate(&self, p: &[f64; D], mut f: impl FnMut(usize)) {
        let c = self.coords(p);
        let total = 3usize.pow(D as u32);
        'cells: for m in 0..total {
            let mut mm = m;
            let mut nc = [0usize; D];
            for a in 0..D {
                let off = (mm % 3) as i64 - 1;
                mm /= 3;
                let mut k = c[a] as i64 + off;
                let n = self.n[a] as i64;
                if self.periodic[a] {
                    k = k.rem_euclid(n);
                } else if k < 0 || k >= n {
                    continue 'cells;
                }
                nc[a] = k as usize;
            }
            let l = self.linear(&nc);
            for k in self.cell_start[l]..self.cell_start[l + 1] {
                f(self.order[k as usize] as usize);
            }
        }
    }
}

/// For each particle, the indices of the others within a radius
/// (compressed rows).
#[derive(Debug, Clone, Default)]
pub struct NeighbourList {
    start: Vec<u32>,
    idx: Vec<u32>,
}

impl NeighbourList {
    /// The neighbours of particle `i` (itself excluded).
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.idx[self.start[i] as usize..self.start[i + 1] as usize]
    }

    /// Total number of pairs (each counted from both sides).
    pub fn n_pairs(&self) -> usize {
        self.idx.len()
    }

    /// Rebuilds the lists of the particles at `pos` within `radius`, using
    /// `cells` sorted on the same positions. Two parallel passes.
    pub fn build<const D: usize>(&mut self, cells: &CellList<D>, pos: &[Vec<f64>; D], radius: f64) {
        self.build_with(cells, pos, |_| radius);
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
        let np = pos[0].len();
        let point = |i: usize| -> [f64; D] { std::array::from_fn(|a| pos[a][i]) };
        let near = |i: usize, p: &[f64; D], ri: f64, j: usize| -> bool {
            if j == i {
                return false;
            }
            let d = cells.delta(p, &point(j));
            let r2 = d.iter().map(|x| x * x).sum::<f64>();
            let rj = radius(j);
            let rr = ri.max(rj);
            r2 < rr * rr
        };
        self.start.resize(np + 1, 0);
        self.start[0] = 0;
        self.start[1..]
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, s)| {
                let p = point(i);
                let ri = radius(i);
                let mut n = 0u32;
                cells.for_each_candidate(&p, |j| {
                    if near(i, &p, ri, j) {
                        n += 1;
                    }
                });
                *s = n;
            });
        for i in 0..np {
            self.start[i + 1] += self.start[i];
        }
        self.idx.resize(self.start[np] as usize, 0);
        let out = SharedMut(self.idx.as_mut_ptr());
        let start = &self.start;
        (0..np).into_par_iter().for_each(|i| {
            let p = point(i);
            let ri = radius(i);
            let mut k = start[i] as usize;
            cells.for_each_candidate(&p, |j| {
                if near(i, &p, ri, j) {
                    // SAFETY: particle i owns [start[i], start[i + 1]).
                    unsafe { out.write(k, j as u32) };
                    k += 1;
                }
            });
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
        let mut cells = CellList::<D>::new([0.0; D], [1.0; D], r, periodic).unwrap();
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
        // Reordering by cell keeps the neighbour sets (as sets of ids).
        let mut moved = pos.clone();
        let mut ids: Vec<u32> = (0..pos[0].len() as u32).collect();
        let (mut s, mut su) = (Vec::new(), Vec::new());
        for m in moved.iter_mut() {
            cells.permute(m, &mut s);
        }
        cells.permute_u32(&mut ids, &mut su);
        cells.sort(&moved);
        nl.build(&cells, &moved, r);
        for k in 0..ids.len() {
            let mut got: Vec<u32> = nl.of(k).iter().map(|&j| ids[j as usize]).collect();
            got.sort_unstable();
            assert_eq!(
                got,
                brute(
                    &CellList::<D>::new([0.0; D], [1.0; D], r, periodic).unwrap(),
                    &pos,
                    r,
                    ids[k] as usize
                )
            );
        }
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
