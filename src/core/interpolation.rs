//! Particle-to-mesh (P2M) and mesh-to-particle (M2P) interpolation with the
//! M4' kernel in 1D, 2D and 3D (tensor products), on periodic or free grids.
//!
//! Cost: 4 nodes per particle in 1D, 16 in 2D, 64 in 3D, for each of P2M and
//! M2P (one fused multiply-add per node and field).
//!
//! # Race-free parallel P2M
//!
//! The scatter `grid[node] += q_p W(x_node - x_p)` has write conflicts between
//! particles that share nodes. Instead of atomics or locks we:
//!
//! 1. counting-sort the particles by *strip* (blocks of `S >= 4` consecutive
//!    rows of the slowest axis: y in 2D, z in 3D, x in 1D);
//! 2. let every strip scatter into its own private tile covering its rows plus
//!    the 3 halo rows the M4' stencil reaches (`S + 3` rows, and 3 halo
//!    columns, so the hot loop has no wrap-around or bounds logic); strips are
//!    processed in parallel and nothing is shared;
//! 3. reduce: each output row (processed in parallel) gathers the tile rows
//!    that map onto it, folding halos periodically or dropping them for free
//!    grids.
//!
//! The result is deterministic (independent of the thread count: the strip
//! layout depends only on the grid size and sums are taken in a fixed order).
//! Tiles, keys and permutation live in [`P2m`] and are reused between calls,
//! so the hot loops allocate nothing once buffers have grown.
//!
//! # 2D kernels
//!
//! The 2D P2M (banded path, see [`P2m`]) and M2P work on blocks of 64
//! particles: grid coordinates and M4' weights are first computed across
//! the block's particles (a loop that vectorises), then each particle
//! updates or reads its 4 rows of 4 contiguous nodes as 4-wide vectors,
//! without bounds checks in the interior. The scatter visits a block's
//! particles 4 apart (`0, 4, 8, .., 1, 5, ..`): particles in lattice order
//! hit overlapping nodes, and updating neighbours back to back would chain
//! every load-add-store through store forwarding. Both are compiled for
//! AVX2 and AVX-512 (fused multiply-adds) and chosen at run time
//! ([`crate::core::isa::detected_isa`]). Particles known to sit on
//! lattice nodes are gathered by [`m2p_2d_at_nodes`] (one read per field).
//!
//! # Boundaries
//!
//! * [`Boundary::Periodic`]: positions are wrapped into the box
//!   `[x0, x0 + n h)` and node indices wrap.
//! * [`Boundary::Free`]: the grid is a window of an unbounded lattice; nodes
//!   outside it are dropped by P2M and read as zero by M2P. The vortex solver
//!   builds its free grids with a margin (see
//!   [`crate::core::grid::GridSpec2::covering`]) so nothing is dropped; P2M
//!   reports how many particles were not deposited entirely.

use crate::core::grid::{min_max_finite, GridSpec1, GridSpec2, GridSpec3};
use crate::core::isa::{detected_isa, madd, run_with, IsaKernel};
use crate::core::m4;
use crate::core::parallel::for_each_block;
use rayon::prelude::*;

/// Boundary treatment of a grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Boundary {
    /// Periodic box of `n` nodes per axis (node `n` is node `0`).
    Periodic,
    /// Window of an unbounded lattice; field is zero outside.
    Free,
}

/// Grid coordinates beyond this magnitude are treated as far outside the
/// grid (keeps the integer stencil arithmetic from overflowing).
const FAR: f64 = 1e15;

/// `|s| < FAR` (false for NaN).
#[inline(always)]
fn within(s: f64) -> bool {
    s.abs() < FAR
}

/// Particles per parallel work unit in M2P.
const M2P_BLOCK: usize = 2048;

/// One grid axis as seen by the interpolation kernels.
#[derive(Clone, Copy, Debug)]
struct Axis {
    x0: f64,
    inv_h: f64,
    n: usize,
    periodic: bool,
}

impl Axis {
    fn new(x0: f64, h: f64, n: usize, bc: Boundary) -> Self {
        let periodic = bc == Boundary::Periodic;
        assert!(
            !periodic || n >= 4,
            "periodic M4' interpolation needs >= 4 nodes per axis"
        );
        Self {
            x0,
            inv_h: 1.0 / h,
            n,
            periodic,
        }
    }

    /// Grid coordinate of `x` (cells from node 0), wrapped into `[0, n)` for
    /// periodic axes. Non-finite input stays non-finite; on periodic axes
    /// coordinates beyond `FAR` cells (corrupt positions) become NaN.
    #[inline(always)]
    fn coord(&self, x: f64) -> f64 {
        let s = (x - self.x0) * self.inv_h;
        if self.periodic {
            if !within(s) {
                // Cannot be wrapped accurately: treat as corrupt.
                return f64::NAN;
            }
            let nf = self.n as f64;
            let mut w = s - nf * m4::floor_i64(s / nf) as f64;
            if w >= nf {
                w -= nf;
            }
            if w < 0.0 {
                w = 0.0;
            }
            w
        } else {
            s
        }
    }

    /// `floor(s)` if the particle can be deposited on this axis (finite and,
    /// for free grids, inside `[0, n)`), and whether its whole stencil
    /// `floor(s)-1 ..= floor(s)+2` lies inside the grid.
    #[inline(always)]
    fn cell(&self, s: f64) -> Option<(usize, bool)> {
        // Reject NaN/inf and values whose floor would not fit an i64.
        if !within(s) {
            return None;
        }
        let f = m4::floor_i64(s);
        if self.periodic {
            return Some((f as usize, true));
        }
        if f < 0 || f >= self.n as i64 {
            return None;
        }
        let i = f as usize;
        Some((i, i >= 1 && i + 2 < self.n))
    }

    /// Node indices and weights of the M2P stencil of coordinate `s`; for free
    /// grids, nodes outside the grid get weight 0 (and a dummy index 0).
    #[inline(always)]
    fn gather_stencil(&self, s: f64) -> ([usize; 4], [f64; 4]) {
        let (i0, mut w) = m4::stencil(s);
        let n = self.n as i64;
        let mut idx = [0usize; 4];
        for a in 0..4 {
            let mut i = i0 + a as i64;
            if self.periodic {
                if i < 0 {
                    i += n;
                } else if i >= n {
                    i -= n;
                }
                idx[a] = i as usize;
            } else if i >= 0 && i < n {
                idx[a] = i as usize;
            } else {
                w[a] = 0.0;
            }
        }
        (idx, w)
    }

    /// Output node of unwrapped index `u` (`-1 ..= n + 1`), if any.
    #[inline(always)]
    fn fold(&self, u: i64) -> Option<usize> {
        let n = self.n as i64;
        if u >= 0 && u < n {
            Some(u as usize)
        } else if self.periodic {
            Some(u.rem_euclid(n) as usize)
        } else {
            None
        }
    }
}

/// Strip layout along the slowest axis.
#[derive(Clone, Copy, Debug)]
struct Strips {
    /// Rows per strip (>= 4, so a row meets at most two tiles).
    rows: usize,
    count: usize,
}

impl Strips {
    fn new(n_slow: usize) -> Self {
        let rows = n_slow.div_ceil(16).max(4);
        Self {
            rows,
            count: n_slow.div_ceil(rows).max(1),
        }
    }
}

/// Particles per chunk of the banded scatter (fixed, so results do not
/// depend on the thread count).
const BAND_CHUNK: usize = 1 << 14;

/// Rows of the slow axis reached by one chunk of particles.
#[derive(Clone, Copy, Debug, Default)]
struct Band {
    /// `floor` of the smallest slow-axis coordinate; tile row 0 is the
    /// unwrapped grid row `first - 1`.
    first: usize,
    /// Tile rows (`floor(max) - floor(min) + 4`).
    rows: usize,
    /// Offset of the tile, in rows, in the tile buffer.
    offset: usize,
    /// All particles finite and (free grids) entirely inside.
    ok: bool,
}

impl Band {
    fn of_chunk(geom: &[(&[f64], Axis)], range: std::ops::Range<usize>) -> Self {
        let mut band = Band {
            ok: true,
            ..Band::default()
        };
        for (d, (pos, ax)) in geom.iter().enumerate() {
            let (lo, hi, finite) = min_max_finite(&pos[range.clone()]);
            if !finite {
                band.ok = false;
                return band;
            }
            let (slo, shi) = ((lo - ax.x0) * ax.inv_h, (hi - ax.x0) * ax.inv_h);
            if !(within(slo) && within(shi)) {
                band.ok = false;
                return band;
            }
            let (flo, fhi) = (m4::floor_i64(slo), m4::floor_i64(shi));
            let slow = d + 1 == geom.len();
            if ax.periodic {
                if slow {
                    let nf = ax.n as i64;
                    // Same period for the whole chunk: wrapping is a shift.
                    let (plo, phi) = (flo.div_euclid(nf), fhi.div_euclid(nf));
                    // Away from the seam, s - plo n is computed exactly by
                    // `Axis::coord`, so its floor is flo - plo n.
                    let shift = plo * nf;
                    if plo == phi && flo - shift >= 1 && fhi - shift + 2 <= nf {
                        band.first = (flo - shift) as usize;
                        band.rows = (fhi - flo) as usize + 4;
                    } else {
                        band.first = 0;
                        band.rows = ax.n + 3;
                    }
                }
            } else {
                if flo < 1 || fhi + 2 >= ax.n as i64 {
                    band.ok = false;
                    return band;
                }
                if slow {
                    band.first = flo as usize;
                    band.rows = (fhi - flo) as usize + 4;
                }
            }
        }
        band
    }
}

/// Runs `f(c, tile_c)` for chunks `c0..c1` in parallel on their disjoint
/// tiles (`bands[c].rows * plane` values each), splitting recursively.
fn deposit_bands(
    bands: &[Band],
    c0: usize,
    c1: usize,
    tiles: &mut [f64],
    plane: usize,
    f: &(impl Fn(usize, &mut [f64]) + Sync),
) {
    if c1 - c0 == 1 {
        f(c0, tiles);
        return;
    }
    if c1 == c0 {
        return;
    }
    let mid = (c0 + c1) / 2;
    let split = (bands[mid].offset - bands[c0].offset) * plane;
    let (a, b) = tiles.split_at_mut(split);
    rayon::join(
        || deposit_bands(bands, c0, mid, a, plane, f),
        || deposit_bands(bands, mid, c1, b, plane, f),
    );
}

/// Scratch state of the parallel, race-free P2M (see the module docs).
/// Reuse one instance between calls: nothing is allocated once the buffers
/// have reached the largest size seen.
#[derive(Debug, Default)]
pub struct P2m {
    /// Strip of each particle (`u32::MAX`: not deposited).
    keys: Vec<u32>,
    /// Particle indices sorted (stably) by strip.
    order: Vec<u32>,
    /// `order[starts[k]..starts[k + 1]]` are the particles of strip `k`.
    starts: Vec<usize>,
    /// Running insertion cursors of the counting sort.
    cursors: Vec<usize>,
    /// Private tiles (one per strip or per band).
    tiles: Vec<f64>,
    /// Row bands of the particle chunks (banded scatter).
    bands: Vec<Band>,
    /// Always use the sorted path (tests).
    sorted_only: bool,
    /// `max |out|` of the last call (taken in the reduction, for free).
    max_abs: f64,
}

impl P2m {
    /// Empty scratch; buffers grow on first use and are reused.
    pub fn new() -> Self {
        Self::default()
    }

    /// Largest `|value|` of the last output (NaN values ignored), found
    /// while reducing the tiles, so it costs no pass over the grid.
    pub fn max_abs(&self) -> f64 {
        self.max_abs
    }

    /// P2M driver: tries the sort-free *banded* scatter and falls back to
    /// the strip-sorted one ([`P2m::scatter_sorted`]).
    ///
    /// Banded scatter: particles are cut into fixed chunks of consecutive
    /// indices; each chunk gets a private tile spanning the rows its
    /// particles reach. Particles produced by remeshing come in lattice order
    /// and move little per step, so a chunk covers a narrow band of rows and
    /// the tiles together are barely larger than the grid; no sort is
    /// needed. Chunks whose particles are non-finite or not entirely inside a
    /// free grid, or scrambled particle orders (tiles much larger than the
    /// grid), use the sorted path. `geom` lists `(positions, axis)` per
    /// dimension, slowest axis last.
    ///
    /// `deposit_run(tile, first, range)` deposits the particles `range` of
    /// one chunk on the banded path (all of them finite and, on free grids,
    /// entirely inside), `deposit` one particle on the sorted path.
    #[allow(clippy::too_many_arguments)]
    fn scatter<C, D, R, Fo>(
        &mut self,
        n_particles: usize,
        geom: &[(&[f64], Axis)],
        plane: usize,
        out_plane: usize,
        out: &mut [f64],
        cell: C,
        deposit: D,
        deposit_run: R,
        fold: Fo,
    ) -> usize
    where
        C: Fn(usize) -> Option<(usize, bool)> + Sync,
        D: Fn(&mut [f64], usize, usize) + Sync,
        R: Fn(&mut [f64], usize, std::ops::Range<usize>) + Sync,
        Fo: Fn(&[f64], &mut [f64]) + Sync,
    {
        let slow = geom[geom.len() - 1].1;
        assert_eq!(out.len(), out_plane * slow.n, "P2M output has wrong size");
        let nch = n_particles.div_ceil(BAND_CHUNK);
        self.bands.clear();
        self.bands.resize(nch, Band::default());
        self.bands.par_iter_mut().enumerate().for_each(|(c, b)| {
            let range = c * BAND_CHUNK..((c + 1) * BAND_CHUNK).min(n_particles);
            *b = Band::of_chunk(geom, range);
        });
        let mut total = 0usize;
        let mut ok = true;
        for b in self.bands.iter_mut() {
            ok &= b.ok;
            b.offset = total;
            total += b.rows;
        }
        if !ok || self.sorted_only || total > 3 * slow.n + 8 * nch {
            return self.scatter_sorted(
                n_particles,
                slow,
                plane,
                out_plane,
                out,
                cell,
                deposit,
                fold,
            );
        }
        self.tiles.resize(total * plane, 0.0);
        let bands = &self.bands;
        deposit_bands(bands, 0, nch, &mut self.tiles, plane, &|c, tile| {
            tile.fill(0.0);
            let first = bands[c].first;
            let end = ((c + 1) * BAND_CHUNK).min(n_particles);
            deposit_run(tile, first, c * BAND_CHUNK..end);
        });
        let tiles = &self.tiles;
        let n_slow = slow.n as i64;
        self.max_abs = out
            .par_chunks_mut(out_plane)
            .enumerate()
            .map(|(r, out_row)| {
                out_row.fill(0.0);
                let r = r as i64;
                let candidates: [i64; 3] = [r, r - n_slow, r + n_slow];
                let ncand = if slow.periodic { 3 } else { 1 };
                for b in bands {
                    // Tile row 0 is the unwrapped row first - 1.
                    let lo = b.first as i64 - 1;
                    for &u in &candidates[..ncand] {
                        let local = u - lo;
                        if local >= 0 && (local as usize) < b.rows {
                            let off = (b.offset + local as usize) * plane;
                            fold(&tiles[off..off + plane], out_row);
                        }
                    }
                }
                max_abs_of(out_row)
            })
            .reduce(|| 0.0, f64::max);
        0
    }

    /// Generic strip scatter. `cell(p)` gives the slow-axis cell of particle
    /// `p` (None: not deposited) and whether its whole stencil is inside;
    /// `deposit(tile, strip_first_row, p)` adds the particle into its tile;
    /// `fold(tile_plane, out_plane)` adds one padded tile plane into an
    /// output plane. Returns the number of particles not deposited entirely.
    #[allow(clippy::too_many_arguments)]
    fn scatter_sorted<C, D, Fo>(
        &mut self,
        n_particles: usize,
        slow: Axis,
        plane: usize,
        out_plane: usize,
        out: &mut [f64],
        cell: C,
        deposit: D,
        fold: Fo,
    ) -> usize
    where
        C: Fn(usize) -> Option<(usize, bool)> + Sync,
        D: Fn(&mut [f64], usize, usize) + Sync,
        Fo: Fn(&[f64], &mut [f64]) + Sync,
    {
        assert_eq!(out.len(), out_plane * slow.n, "P2M output has wrong size");
        assert!(
            n_particles < u32::MAX as usize,
            "too many particles for u32 keys"
        );
        let strips = Strips::new(slow.n);
        let s_rows = strips.rows;

        // 1. Strip keys (parallel) and count of incompletely deposited ones.
        self.keys.resize(n_particles, u32::MAX);
        let incomplete: usize = self
            .keys
            .par_chunks_mut(8192)
            .enumerate()
            .map(|(c, ks)| {
                let mut bad = 0;
                for (k, key) in ks.iter_mut().enumerate() {
                    match cell(c * 8192 + k) {
                        Some((j, inside)) => {
                            *key = (j / s_rows) as u32;
                            bad += usize::from(!inside);
                        }
                        None => {
                            *key = u32::MAX;
                            bad += 1;
                        }
                    }
                }
                bad
            })
            .sum();

        // 2. Stable counting sort by strip (serial, O(N), branch-light).
        self.starts.clear();
        self.starts.resize(strips.count + 1, 0);
        for &k in &self.keys {
            if k != u32::MAX {
                self.starts[k as usize + 1] += 1;
            }
        }
        for k in 0..strips.count {
            self.starts[k + 1] += self.starts[k];
        }
        let total = self.starts[strips.count];
        self.order.resize(total, 0);
        self.cursors.clear();
        self.cursors.extend_from_slice(&self.starts[..strips.count]);
        for (p, &k) in self.keys.iter().enumerate() {
            if k != u32::MAX {
                let c = &mut self.cursors[k as usize];
                self.order[*c] = p as u32;
                *c += 1;
            }
        }

        // 3. Private tiles, in parallel over strips.
        let tile_len = (s_rows + 3) * plane;
        self.tiles.resize(strips.count * tile_len, 0.0);
        let order = &self.order;
        let starts = &self.starts;
        self.tiles
            .par_chunks_mut(tile_len)
            .enumerate()
            .for_each(|(k, tile)| {
                let (a, b) = (starts[k], starts[k + 1]);
                if a == b {
                    return;
                }
                tile.fill(0.0);
                let first_row = k * s_rows;
                for &p in &order[a..b] {
                    deposit(tile, first_row, p as usize);
                }
            });

        // 4. Reduce: every output row gathers the tile rows that map onto it.
        let tiles = &self.tiles;
        let n_slow = slow.n as i64;
        self.max_abs = out
            .par_chunks_mut(out_plane)
            .enumerate()
            .map(|(r, out_row)| {
                out_row.fill(0.0);
                let r = r as i64;
                let candidates: [i64; 3] = [r, r - n_slow, r + n_slow];
                let ncand = if slow.periodic { 3 } else { 1 };
                for &u in &candidates[..ncand] {
                    // Tile k holds unwrapped rows [kS - 1, kS + S + 2).
                    let s = s_rows as i64;
                    let k_hi = (u + 1).div_euclid(s);
                    for k in [k_hi - 1, k_hi] {
                        if k < 0 || k >= strips.count as i64 {
                            continue;
                        }
                        let local = u - (k * s - 1);
                        if local < 0 || local >= s + 3 {
                            continue;
                        }
                        let k = k as usize;
                        if starts[k] == starts[k + 1] {
                            continue;
                        }
                        let off = k * tile_len + local as usize * plane;
                        fold(&tiles[off..off + plane], out_row);
                    }
                }
                max_abs_of(out_row)
            })
            .reduce(|| 0.0, f64::max);
        incomplete
    }

    /// 1D P2M: `out[i] = sum_p q_p M4'((x_i - x_p)/h)`. Returns the number of
    /// particles not deposited entirely: on free grids a particle whose cell
    /// `floor((x - x0)/h)` lies outside `[0, n)` is dropped and one whose
    /// stencil only partly overlaps the grid is clipped; non-finite positions
    /// are dropped on any grid.
    pub fn p2m_1d(
        &mut self,
        grid: &GridSpec1,
        bc: Boundary,
        x: &[f64],
        q: &[f64],
        out: &mut [f64],
    ) -> usize {
        assert_eq!(x.len(), q.len());
        let ax = Axis::new(grid.x0, grid.h, grid.n, bc);
        let deposit = |tile: &mut [f64], first: usize, p: usize| {
            let (i0, w) = m4::stencil(ax.coord(x[p]));
            let local = (i0 + 1) as usize - first;
            let t = &mut tile[local..local + 4];
            for a in 0..4 {
                t[a] += q[p] * w[a];
            }
        };
        self.scatter(
            x.len(),
            &[(x, ax)],
            1,
            1,
            out,
            |p| ax.cell(ax.coord(x[p])),
            deposit,
            |tile, first, r| r.for_each(|p| deposit(tile, first, p)),
            |t, o| o[0] += t[0],
        )
    }

    /// 2D P2M (16 nodes per particle): `out[i + nx j] = sum_p q_p W_ij(x_p)`
    /// with `W` the tensor-product M4'. `out` must have `grid.len()` values.
    /// Returns the number of particles not deposited entirely.
    pub fn p2m_2d(
        &mut self,
        grid: &GridSpec2,
        bc: Boundary,
        x: &[f64],
        y: &[f64],
        q: &[f64],
        out: &mut [f64],
    ) -> usize {
        self.p2m_2d_scaled(grid, bc, x, y, q, 1.0, out)
    }

    /// [`P2m::p2m_2d`] multiplied by `scale` (applied in the reduction, so
    /// turning circulation into vorticity, `scale = 1/h^2`, costs no pass).
    #[allow(clippy::too_many_arguments)]
    pub fn p2m_2d_scaled(
        &mut self,
        grid: &GridSpec2,
        bc: Boundary,
        x: &[f64],
        y: &[f64],
        q: &[f64],
        scale: f64,
        out: &mut [f64],
    ) -> usize {
        assert!(x.len() == y.len() && x.len() == q.len());
        let ax = Axis::new(grid.x0, grid.h, grid.nx, bc);
        let ay = Axis::new(grid.y0, grid.h, grid.ny, bc);
        let pw = grid.nx + 3; // padded row: unwrapped columns -1 ..= nx + 1
        let isa = detected_isa();
        // The blocked kernel converts coordinates to i32.
        let small = grid.nx.max(grid.ny) < (i32::MAX as usize) / 2;
        let deposit = |tile: &mut [f64], first: usize, p: usize| {
            let (i0, wx) = m4::stencil(ax.coord(x[p]));
            let (j0, wy) = m4::stencil(ay.coord(y[p]));
            let col = (i0 + 1) as usize;
            let row = (j0 + 1) as usize - first;
            let qp = q[p];
            for (b, wyb) in wy.iter().enumerate() {
                let base = (row + b) * pw + col;
                let t = &mut tile[base..base + 4];
                let qb = qp * wyb;
                for a in 0..4 {
                    t[a] += qb * wx[a];
                }
            }
        };
        self.scatter(
            x.len(),
            &[(x, ax), (y, ay)],
            pw,
            grid.nx,
            out,
            |p| {
                let (_, in_x) = ax.cell(ax.coord(x[p]))?;
                let (j, in_y) = ay.cell(ay.coord(y[p]))?;
                Some((j, in_x && in_y))
            },
            deposit,
            |tile, first, r| {
                if !small {
                    return r.for_each(|p| deposit(tile, first, p));
                }
                let run = Run2 {
                    ax,
                    ay,
                    x: &x[r.clone()],
                    y: &y[r.clone()],
                    q: &q[r],
                    pw,
                    first,
                };
                run_with(isa, DepositRun2d { run: &run, tile });
            },
            |t, o| fold_row(ax, t, o, scale),
        )
    }

    /// 3D P2M (64 nodes per particle), `out[i + nx (j + ny k)]`.
    /// Returns the number of particles not deposited entirely.
    #[allow(clippy::too_many_arguments)]
    pub fn p2m_3d(
        &mut self,
        grid: &GridSpec3,
        bc: Boundary,
        x: &[f64],
        y: &[f64],
        z: &[f64],
        q: &[f64],
        out: &mut [f64],
    ) -> usize {
        assert!(x.len() == y.len() && x.len() == z.len() && x.len() == q.len());
        let ax = Axis::new(grid.x0, grid.h, grid.nx, bc);
        let ay = Axis::new(grid.y0, grid.h, grid.ny, bc);
        let az = Axis::new(grid.z0, grid.h, grid.nz, bc);
        let pw = grid.nx + 3;
        let ph = grid.ny + 3;
        let nx = grid.nx;
        let deposit = |tile: &mut [f64], first: usize, p: usize| {
            let (i0, wx) = m4::stencil(ax.coord(x[p]));
            let (j0, wy) = m4::stencil(ay.coord(y[p]));
            let (k0, wz) = m4::stencil(az.coord(z[p]));
            let col = (i0 + 1) as usize;
            let row = (j0 + 1) as usize;
            let lay = (k0 + 1) as usize - first;
            let qp = q[p];
            for (c, wzc) in wz.iter().enumerate() {
                for (b, wyb) in wy.iter().enumerate() {
                    let base = ((lay + c) * ph + row + b) * pw + col;
                    let t = &mut tile[base..base + 4];
                    let qb = qp * wzc * wyb;
                    for a in 0..4 {
                        t[a] += qb * wx[a];
                    }
                }
            }
        };
        self.scatter(
            x.len(),
            &[(x, ax), (y, ay), (z, az)],
            pw * ph,
            grid.nx * grid.ny,
            out,
            |p| {
                let (_, in_x) = ax.cell(ax.coord(x[p]))?;
                let (_, in_y) = ay.cell(ay.coord(y[p]))?;
                let (k, in_z) = az.cell(az.coord(z[p]))?;
                Some((k, in_x && in_y && in_z))
            },
            deposit,
            |tile, first, r| r.for_each(|p| deposit(tile, first, p)),
            |t, o| {
                for pj in 0..ph {
                    if let Some(j) = ay.fold(pj as i64 - 1) {
                        fold_row(
                            ax,
                            &t[pj * pw..(pj + 1) * pw],
                            &mut o[j * nx..(j + 1) * nx],
                            1.0,
                        );
                    }
                }
            },
        )
    }
}

/// `max |v|` of a slice (NaN ignored); 4 lanes so that it vectorises.
#[inline]
fn max_abs_of(v: &[f64]) -> f64 {
    let mut m = [0.0f64; 4];
    let mut it = v.chunks_exact(4);
    for c in &mut it {
        for a in 0..4 {
            m[a] = m[a].max(c[a].abs());
        }
    }
    for &x in it.remainder() {
        m[0] = m[0].max(x.abs());
    }
    m[0].max(m[1]).max(m[2].max(m[3]))
}

/// Adds a padded tile row (unwrapped columns `-1 ..= n + 1`) into an output
/// row of `n` nodes, wrapping or dropping the halo.
#[inline]
fn fold_row(ax: Axis, t: &[f64], o: &mut [f64], scale: f64) {
    let n = ax.n;
    for (oi, ti) in o.iter_mut().zip(&t[1..n + 1]) {
        *oi += scale * ti;
    }
    if ax.periodic {
        o[n - 1] += scale * t[0];
        o[0] += scale * t[n + 1];
        o[1] += scale * t[n + 2];
    }
}

/// Particles whose M4' stencils the 2D kernels compute together, in a loop
/// across particles that vectorises, before scattering or gathering with
/// them (64: a block's stencils take 4.6 KB, in L1).
const STENCIL_BLOCK: usize = 64;

/// M4' stencils of up to [`STENCIL_BLOCK`] particles along one axis,
/// weights stored by node (`w[a][k]`) so that computing them vectorises.
struct BlockStencils {
    /// `floor(s)`: the stencil is `floor(s) - 1 ..= floor(s) + 2`.
    cell: [i32; STENCIL_BLOCK],
    /// Weight of node `a` of particle `k`.
    w: [[f64; STENCIL_BLOCK]; 4],
}

impl BlockStencils {
    fn new() -> Self {
        Self {
            cell: [0; STENCIL_BLOCK],
            w: [[0.0; STENCIL_BLOCK]; 4],
        }
    }

    /// Stencils of the grid coordinates `s` (at most [`STENCIL_BLOCK`]).
    ///
    /// # Safety
    /// Every `s` must be in `[0, i32::MAX)` (NaN excluded): truncation is
    /// then `floor` and the conversion is exact.
    #[inline(always)]
    unsafe fn compute(&mut self, s: &[f64]) {
        let n = s.len().min(STENCIL_BLOCK);
        for (k, &sk) in s[..n].iter().enumerate() {
            // SAFETY: 0 <= s < i32::MAX by the caller's contract.
            let f: i32 = unsafe { sk.to_int_unchecked() };
            self.cell[k] = f;
            let [w0, w1, w2, w3] = m4::weights(sk - f as f64);
            self.w[0][k] = w0;
            self.w[1][k] = w1;
            self.w[2][k] = w2;
            self.w[3][k] = w3;
        }
    }

    /// The 4 weights of particle `k`.
    #[inline(always)]
    fn weights(&self, k: usize) -> [f64; 4] {
        [self.w[0][k], self.w[1][k], self.w[2][k], self.w[3][k]]
    }
}

/// Grid coordinates of a block of positions along `ax` into `s`
/// (the affine map on free axes, vectorised; wrapped on periodic ones).
#[inline(always)]
fn block_coords(ax: Axis, pos: &[f64], s: &mut [f64; STENCIL_BLOCK]) {
    let n = pos.len().min(STENCIL_BLOCK);
    if ax.periodic {
        for k in 0..n {
            s[k] = ax.coord(pos[k]);
        }
    } else {
        for k in 0..n {
            s[k] = (pos[k] - ax.x0) * ax.inv_h;
        }
    }
}

/// One chunk of the banded 2D P2M: particles whose stencils lie entirely
/// inside the padded tile (rows `first - 1 ..`, `pw` columns).
struct Run2<'a> {
    ax: Axis,
    ay: Axis,
    x: &'a [f64],
    y: &'a [f64],
    q: &'a [f64],
    pw: usize,
    first: usize,
}

/// Banded 2D P2M of one chunk. Per block of [`STENCIL_BLOCK`] particles the
/// stencils are computed first (vectorised across particles); the scatter
/// then visits the block's particles in the order `0, 4, 8, .., 1, 5, ..`:
/// particles come in lattice order, so neighbours in the array hit
/// overlapping nodes, and updating them back to back chains every
/// load-add-store through store forwarding (which also fails for the
/// partially overlapping 4-wide row updates). Four apart, consecutive
/// updates touch disjoint nodes and run in parallel. Cost: 4 rows x (one
/// 4-wide load, multiply-add, store) per particle.
#[inline(always)]
fn deposit_run_2d<const FUSED: bool>(run: &Run2, tile: &mut [f64]) {
    let Run2 {
        ax,
        ay,
        x,
        y,
        q,
        pw,
        first,
    } = *run;
    let mut sx = [0.0; STENCIL_BLOCK];
    let mut sy = [0.0; STENCIL_BLOCK];
    let mut stx = BlockStencils::new();
    let mut sty = BlockStencils::new();
    // Every stencil's 4 rows lie in the tile: checked once per particle
    // (`base <= limit`) before the unchecked row updates.
    let limit = tile
        .len()
        .checked_sub(3 * pw + 4)
        .expect("P2M tile shorter than one stencil");
    let ptr = tile.as_mut_ptr();
    for start in (0..x.len()).step_by(STENCIL_BLOCK) {
        let end = (start + STENCIL_BLOCK).min(x.len());
        let n = end - start;
        block_coords(ax, &x[start..end], &mut sx);
        block_coords(ay, &y[start..end], &mut sy);
        // SAFETY: the banded path only runs on chunks whose particles are
        // finite and (free grids) have their whole stencil inside the grid,
        // so `s >= 1`; periodic coordinates are wrapped into `[0, n)`; grid
        // sizes are checked to be below `i32::MAX` by the caller.
        unsafe {
            stx.compute(&sx[..n]);
            sty.compute(&sy[..n]);
        }
        for r in 0..4 {
            let mut k = r;
            while k < n {
                let col = stx.cell[k] as usize;
                let row = (sty.cell[k] as usize).wrapping_sub(first);
                let base = row.wrapping_mul(pw).wrapping_add(col);
                assert!(base <= limit, "banded P2M stencil outside its tile");
                let qp = q[start + k];
                let (wx, wy) = (stx.weights(k), sty.weights(k));
                for (b, wyb) in wy.iter().enumerate() {
                    let qb = qp * wyb;
                    // SAFETY: base + b pw + 3 < limit + 3 pw + 4 = tile.len().
                    unsafe {
                        let t = ptr.add(base + b * pw);
                        for (a, &wxa) in wx.iter().enumerate() {
                            *t.add(a) = madd::<FUSED>(qb, wxa, *t.add(a));
                        }
                    }
                }
                k += 4;
            }
        }
    }
}

/// The arguments of a [`deposit_run_2d`] call, for [`run_with`].
struct DepositRun2d<'a> {
    run: &'a Run2<'a>,
    tile: &'a mut [f64],
}

impl IsaKernel for DepositRun2d<'_> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        deposit_run_2d::<FUSED>(self.run, self.tile)
    }
}

/// M2P of one particle at grid coordinates `(sx, sy)` with the general
/// stencil (wrapped on periodic, clipped on free grids); NaN for
/// non-finite, 0 far outside a free grid.
#[inline(always)]
fn gather_one_2d<const F: usize>(
    ax: Axis,
    ay: Axis,
    fields: &[&[f64]; F],
    sx: f64,
    sy: f64,
) -> [f64; F] {
    let (nx, ny) = (ax.n, ay.n);
    if !(sx.is_finite() && sy.is_finite()) {
        return [f64::NAN; F];
    }
    if !(within(sx) && within(sy)) {
        // Far outside a free grid: the field is zero there.
        return [0.0; F];
    }
    let (i0, wx) = m4::stencil(sx);
    let (j0, wy) = m4::stencil(sy);
    let mut acc = [0.0f64; F];
    if i0 >= 0 && j0 >= 0 && i0 + 3 < nx as i64 && j0 + 3 < ny as i64 {
        // Interior: 4 contiguous rows of 4 nodes.
        let base = i0 as usize + nx * j0 as usize;
        for (f, fld) in fields.iter().enumerate() {
            let mut a = 0.0;
            for (b, wyb) in wy.iter().enumerate() {
                let r = &fld[base + b * nx..base + b * nx + 4];
                a += wyb * (wx[0] * r[0] + wx[1] * r[1] + wx[2] * r[2] + wx[3] * r[3]);
            }
            acc[f] = a;
        }
    } else {
        // Wrapped (periodic) or clipped (free) stencil.
        let (ix, wx) = ax.gather_stencil(sx);
        let (iy, wy) = ay.gather_stencil(sy);
        for b in 0..4 {
            let row = iy[b] * nx;
            for (f, fld) in fields.iter().enumerate() {
                let v = wx[0] * fld[row + ix[0]]
                    + wx[1] * fld[row + ix[1]]
                    + wx[2] * fld[row + ix[2]]
                    + wx[3] * fld[row + ix[3]];
                acc[f] += wy[b] * v;
            }
        }
    }
    acc
}

/// 2D M2P of the particles `x`, `y` into `outs` (one block). Per block of
/// [`STENCIL_BLOCK`] particles: coordinates, an all-interior test and the
/// stencils are computed across particles (vectorised); an interior block
/// then gathers each field as 4 rows of 4 contiguous nodes without bounds
/// checks (`v = sum_b wy_b row_b`, 4-wide, then `sum_a wx_a v_a`); a block
/// with a particle near the edge, outside or non-finite takes
/// [`gather_one_2d`] per particle. Cost per particle and field: 16 loads
/// and multiply-adds (4 with 4-wide vectors).
#[inline(always)]
fn gather_block_2d<const F: usize, const FUSED: bool>(
    ax: Axis,
    ay: Axis,
    fields: &[&[f64]; F],
    x: &[f64],
    y: &[f64],
    o: &mut [&mut [f64]; F],
) {
    let nx = ax.n;
    // Interior: floor(s) - 1 >= 0 and floor(s) + 2 < n, i.e. 1 <= s < n - 2.
    let (hx, hy) = (ax.n as f64 - 2.0, ay.n as f64 - 2.0);
    let small = ax.n.max(ay.n) < (i32::MAX as usize) / 2;
    let mut sx = [0.0; STENCIL_BLOCK];
    let mut sy = [0.0; STENCIL_BLOCK];
    let mut stx = BlockStencils::new();
    let mut sty = BlockStencils::new();
    for start in (0..x.len()).step_by(STENCIL_BLOCK) {
        let end = (start + STENCIL_BLOCK).min(x.len());
        let n = end - start;
        block_coords(ax, &x[start..end], &mut sx);
        block_coords(ay, &y[start..end], &mut sy);
        let mut inside = small;
        for k in 0..n {
            // Non-short-circuit so that the test vectorises; NaN fails it.
            inside &= (sx[k] >= 1.0) & (sx[k] < hx) & (sy[k] >= 1.0) & (sy[k] < hy);
        }
        if !inside {
            for k in 0..n {
                let acc = gather_one_2d(ax, ay, fields, sx[k], sy[k]);
                for f in 0..F {
                    o[f][start + k] = acc[f];
                }
            }
            continue;
        }
        // SAFETY: 1 <= s < n - 2 < i32::MAX for every particle of the block.
        unsafe {
            stx.compute(&sx[..n]);
            sty.compute(&sy[..n]);
        }
        for k in 0..n {
            let (wx, wy) = (stx.weights(k), sty.weights(k));
            let base = (stx.cell[k] - 1) as usize + nx * (sty.cell[k] - 1) as usize;
            for f in 0..F {
                let fld = fields[f];
                let mut v = [0.0f64; 4];
                for (b, wyb) in wy.iter().enumerate() {
                    // SAFETY: the block is interior: base + b nx + 3 <=
                    // (nx - 1) + nx (ny - 1) < fld.len() (checked by the
                    // caller to be nx ny).
                    let r = unsafe { fld.get_unchecked(base + b * nx..base + b * nx + 4) };
                    for a in 0..4 {
                        v[a] = madd::<FUSED>(*wyb, r[a], v[a]);
                    }
                }
                o[f][start + k] = madd::<FUSED>(
                    v[0],
                    wx[0],
                    madd::<FUSED>(v[1], wx[1], madd::<FUSED>(v[2], wx[2], v[3] * wx[3])),
                );
            }
        }
    }
}

/// The arguments of a [`gather_block_2d`] call, for [`run_with`].
struct GatherBlock2d<'a, 'o, const F: usize> {
    ax: Axis,
    ay: Axis,
    fields: &'a [&'a [f64]; F],
    x: &'a [f64],
    y: &'a [f64],
    o: &'a mut [&'o mut [f64]; F],
}

impl<const F: usize> IsaKernel for GatherBlock2d<'_, '_, F> {
    type Output = ();
    #[inline(always)]
    fn run<const FUSED: bool>(self) {
        gather_block_2d::<F, FUSED>(self.ax, self.ay, self.fields, self.x, self.y, self.o)
    }
}

/// 1D M2P: `out[p] = sum_i field[i] M4'((x_i - x_p)/h)`; nodes outside a free
/// grid read as zero; non-finite positions give NaN.
pub fn m2p_1d(grid: &GridSpec1, bc: Boundary, field: &[f64], x: &[f64], out: &mut [f64]) {
    assert_eq!(field.len(), grid.n);
    assert_eq!(x.len(), out.len());
    let ax = Axis::new(grid.x0, grid.h, grid.n, bc);
    for_each_block([out], M2P_BLOCK, &|start, [o]| {
        for (k, ok) in o.iter_mut().enumerate() {
            let s = ax.coord(x[start + k]);
            if !s.is_finite() {
                *ok = f64::NAN;
                continue;
            }
            if !within(s) {
                *ok = 0.0;
                continue;
            }
            let (ix, wx) = ax.gather_stencil(s);
            *ok = (0..4).map(|a| wx[a] * field[ix[a]]).sum();
        }
    });
}

/// Panics unless every field has `nodes` values and every output `particles`.
fn check_m2p_sizes<const F: usize>(
    nodes: usize,
    fields: &[&[f64]; F],
    particles: usize,
    outs: &[&mut [f64]; F],
) {
    for f in fields {
        assert_eq!(f.len(), nodes, "M2P field has wrong size");
    }
    for o in outs {
        assert_eq!(o.len(), particles, "M2P output has wrong size");
    }
}

/// 2D M2P of `F` fields sharing the same stencil (16 nodes per particle per
/// field): `outs[f][p] = sum_ij fields[f][i + nx j] W_ij(x_p)`.
/// Parallel over particle blocks; nothing is allocated.
pub fn m2p_2d<const F: usize>(
    grid: &GridSpec2,
    bc: Boundary,
    fields: [&[f64]; F],
    x: &[f64],
    y: &[f64],
    outs: [&mut [f64]; F],
) {
    assert_eq!(x.len(), y.len());
    check_m2p_sizes(grid.len(), &fields, x.len(), &outs);
    let ax = Axis::new(grid.x0, grid.h, grid.nx, bc);
    let ay = Axis::new(grid.y0, grid.h, grid.ny, bc);
    let isa = detected_isa();
    for_each_block(outs, M2P_BLOCK, &|start, mut o: [&mut [f64]; F]| {
        let end = start + o[0].len();
        let (xb, yb) = (&x[start..end], &y[start..end]);
        run_with(
            isa,
            GatherBlock2d {
                ax,
                ay,
                fields: &fields,
                x: xb,
                y: yb,
                o: &mut o,
            },
        );
    });
}

/// M2P for particles that sit on lattice nodes of `grid` (e.g. just emitted
/// by remeshing onto a lattice-aligned grid of the same spacing): M4' is
/// interpolating (weights `[0, 1, 0, 0]` at a node), so the M2P of such a
/// particle is the field value at its node, read here directly. Cost per
/// particle: 2 position loads and one load per field, instead of 16 loads
/// and multiply-adds per field plus the weights. Equal to [`m2p_2d`] up to
/// the round-off of the grid coordinates (`O(1e-16)` relative). Nodes
/// outside a free grid read as zero; non-finite positions give NaN.
pub fn m2p_2d_at_nodes<const F: usize>(
    grid: &GridSpec2,
    bc: Boundary,
    fields: [&[f64]; F],
    x: &[f64],
    y: &[f64],
    outs: [&mut [f64]; F],
) {
    assert_eq!(x.len(), y.len());
    check_m2p_sizes(grid.len(), &fields, x.len(), &outs);
    let ax = Axis::new(grid.x0, grid.h, grid.nx, bc);
    let ay = Axis::new(grid.y0, grid.h, grid.ny, bc);
    let (nx, ny) = (grid.nx as i64, grid.ny as i64);
    let periodic = bc == Boundary::Periodic;
    for_each_block(outs, M2P_BLOCK, &|start, o: [&mut [f64]; F]| {
        for k in 0..o[0].len() {
            let (sx, sy) = (ax.coord(x[start + k]), ay.coord(y[start + k]));
            let node = if !(sx.is_finite() && sy.is_finite()) {
                Err(f64::NAN)
            } else if !(within(sx) && within(sy)) {
                Err(0.0)
            } else {
                let (mut i, mut j) = (m4::floor_i64(sx + 0.5), m4::floor_i64(sy + 0.5));
                if periodic {
                    // Wrapped coordinates are in [0, n): rounding may give n.
                    i %= nx;
                    j %= ny;
                }
                if (0..nx).contains(&i) && (0..ny).contains(&j) {
                    Ok((i + nx * j) as usize)
                } else {
                    Err(0.0)
                }
            };
            for f in 0..F {
                o[f][k] = match node {
                    Ok(n) => fields[f][n],
                    Err(v) => v,
                };
            }
        }
    });
}

/// 3D M2P of `F` fields (64 nodes per particle per field).
pub fn m2p_3d<const F: usize>(
    grid: &GridSpec3,
    bc: Boundary,
    fields: [&[f64]; F],
    pos: [&[f64]; 3],
    outs: [&mut [f64]; F],
) {
    let [x, y, z] = pos;
    assert!(x.len() == y.len() && x.len() == z.len());
    for f in &fields {
        assert_eq!(f.len(), grid.len(), "M2P field has wrong size");
    }
    let ax = Axis::new(grid.x0, grid.h, grid.nx, bc);
    let ay = Axis::new(grid.y0, grid.h, grid.ny, bc);
    let az = Axis::new(grid.z0, grid.h, grid.nz, bc);
    let (nx, ny) = (grid.nx, grid.ny);
    for_each_block(outs, M2P_BLOCK, &|start, mut o: [&mut [f64]; F]| {
        let len = o[0].len();
        for k in 0..len {
            let p = start + k;
            let (sx, sy, sz) = (ax.coord(x[p]), ay.coord(y[p]), az.coord(z[p]));
            if !(sx.is_finite() && sy.is_finite() && sz.is_finite()) {
                for of in o.iter_mut() {
                    of[k] = f64::NAN;
                }
                continue;
            }
            if !(within(sx) && within(sy) && within(sz)) {
                for of in o.iter_mut() {
                    of[k] = 0.0;
                }
                continue;
            }
            let (ix, wx) = ax.gather_stencil(sx);
            let (iy, wy) = ay.gather_stencil(sy);
            let (iz, wz) = az.gather_stencil(sz);
            let mut acc = [0.0f64; F];
            for c in 0..4 {
                for b in 0..4 {
                    let w = wz[c] * wy[b];
                    let row = (iz[c] * ny + iy[b]) * nx;
                    for f in 0..F {
                        let fld = fields[f];
                        let v = wx[0] * fld[row + ix[0]]
                            + wx[1] * fld[row + ix[1]]
                            + wx[2] * fld[row + ix[2]]
                            + wx[3] * fld[row + ix[3]];
                        acc[f] += w * v;
                    }
                }
            }
            for f in 0..F {
                o[f][k] = acc[f];
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;

    fn naive_p2m_2d(g: &GridSpec2, bc: Boundary, x: &[f64], y: &[f64], q: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; g.len()];
        for p in 0..x.len() {
            for j in 0..g.ny {
                for i in 0..g.nx {
                    let (xn, yn) = g.node(i, j);
                    let mut dx = (x[p] - xn) / g.h;
                    let mut dy = (y[p] - yn) / g.h;
                    if bc == Boundary::Periodic {
                        let (nx, ny) = (g.nx as f64, g.ny as f64);
                        dx -= nx * (dx / nx).round();
                        dy -= ny * (dy / ny).round();
                    }
                    out[g.index(i, j)] += q[p] * m4::m4(dx) * m4::m4(dy);
                }
            }
        }
        out
    }

    fn random_particles(n: usize, lo: f64, hi: f64, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut r = SplitMix64::new(seed);
        let x: Vec<f64> = (0..n).map(|_| r.uniform(lo, hi)).collect();
        let y: Vec<f64> = (0..n).map(|_| r.uniform(lo, hi)).collect();
        let q: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        (x, y, q)
    }

    /// Moments sum q, sum q x, sum q y, sum q x^2, sum q xy, sum q y^2.
    fn moments(x: &[f64], y: &[f64], q: &[f64]) -> [f64; 6] {
        let mut m = [0.0; 6];
        for p in 0..x.len() {
            let (a, b, w) = (x[p], y[p], q[p]);
            m[0] += w;
            m[1] += w * a;
            m[2] += w * b;
            m[3] += w * a * a;
            m[4] += w * a * b;
            m[5] += w * b * b;
        }
        m
    }

    #[test]
    fn parallel_p2m_equals_naive_free_and_periodic() {
        // Periodic box, particles anywhere (wrapped), including far outside.
        let g = GridSpec2::new(-1.0, 0.5, 0.125, 40, 36);
        let (x, y, q) = random_particles(3000, -6.0, 8.0, 11);
        let mut p2m = P2m::new();
        let mut out = vec![0.0; g.len()];
        let bad = p2m.p2m_2d(&g, Boundary::Periodic, &x, &y, &q, &mut out);
        assert_eq!(bad, 0);
        let naive = naive_p2m_2d(&g, Boundary::Periodic, &x, &y, &q);
        let err = out
            .iter()
            .zip(&naive)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "periodic P2M vs naive: {err}");

        // Free grid, particles inside with margin.
        let (x, y, q) = random_particles(3000, 0.7, 3.5, 12);
        let bad = p2m.p2m_2d(&g, Boundary::Free, &x, &y, &q, &mut out);
        assert_eq!(bad, 0, "particles with margin must be deposited entirely");
        let naive = naive_p2m_2d(&g, Boundary::Free, &x, &y, &q);
        let err = out
            .iter()
            .zip(&naive)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "free P2M vs naive: {err}");

        // Free grid with particles outside: they are counted; particles whose
        // cell is outside the window are dropped, the others are clipped to
        // the nodes inside the window.
        let (x, y, q) = random_particles(500, -2.0, 6.0, 13);
        let bad = p2m.p2m_2d(&g, Boundary::Free, &x, &y, &q, &mut out);
        assert!(bad > 100, "expected clipped particles, got {bad}");
        let keep: Vec<bool> = (0..x.len())
            .map(|p| {
                let (sx, sy) = g.coords(x[p], y[p]);
                (0.0..g.nx as f64).contains(&sx.floor()) && (0.0..g.ny as f64).contains(&sy.floor())
            })
            .collect();
        let qk: Vec<f64> = (0..x.len())
            .map(|p| if keep[p] { q[p] } else { 0.0 })
            .collect();
        let naive = naive_p2m_2d(&g, Boundary::Free, &x, &y, &qk);
        let err = out
            .iter()
            .zip(&naive)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "clipped free P2M vs naive: {err}");
    }

    /// Lattice-ordered, jittered particles (the remeshed case, several
    /// chunks) take the banded path; it must equal the sorted path and the
    /// naive sum, also across the periodic seam.
    #[test]
    fn banded_and_sorted_scatter_agree() {
        let mut r = SplitMix64::new(77);
        let (n1, h) = (200usize, 0.01);
        let mut x = Vec::new();
        let mut y = Vec::new();
        for j in 0..n1 {
            for i in 0..n1 {
                x.push(0.3 + i as f64 * h + r.uniform(-1.5, 1.5) * h);
                y.push(-0.2 + j as f64 * h + r.uniform(-1.5, 1.5) * h);
            }
        }
        let q: Vec<f64> = (0..x.len()).map(|_| r.uniform(-1.0, 1.0)).collect();
        assert!(x.len() > 2 * BAND_CHUNK);
        let free = GridSpec2::covering(&x, &y, h, 3).unwrap();
        // Periodic box smaller than the particle cloud: wraps and seams.
        let per = GridSpec2::periodic_box(0.0, 0.0, 1.28, 1.28, 128, 128);
        for (g, bc) in [(free, Boundary::Free), (per, Boundary::Periodic)] {
            let mut a = vec![0.0; g.len()];
            let mut b = vec![0.0; g.len()];
            let mut banded = P2m::new();
            assert_eq!(banded.p2m_2d(&g, bc, &x, &y, &q, &mut a), 0);
            let total: usize = banded.bands.iter().map(|b| b.rows).sum();
            assert!(
                banded.bands.iter().all(|b| b.ok) && total <= 3 * g.ny + 8 * banded.bands.len(),
                "banded path not taken"
            );
            let mut sorted = P2m::new();
            sorted.sorted_only = true;
            assert_eq!(sorted.p2m_2d(&g, bc, &x, &y, &q, &mut b), 0);
            let err = a
                .iter()
                .zip(&b)
                .map(|(p, s)| (p - s).abs())
                .fold(0.0, f64::max);
            assert!(err < 1e-12, "{bc:?}: banded vs sorted {err}");
            let sa: f64 = a.iter().sum();
            let sq: f64 = q.iter().sum();
            assert!((sa - sq).abs() < 1e-10, "{bc:?}: total {sa} vs {sq}");
        }
    }

    /// The blocked 2D M2P (vectorised interior blocks, per-particle
    /// fallback near edges) equals the per-particle gather, and the P2M's
    /// running `max_abs` is the largest |output|.
    #[test]
    fn blocked_m2p_matches_per_particle_gather() {
        let mut r = SplitMix64::new(5);
        let g = GridSpec2::new(0.0, 0.0, 0.01, 90, 70);
        let field: Vec<f64> = (0..g.len()).map(|_| r.uniform(-1.0, 1.0)).collect();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        // Lattice order over the whole grid (interior blocks and blocks
        // with particles at or beyond the edge), jittered.
        for j in 0..g.ny {
            for i in 0..g.nx {
                x.push((i as f64 + r.uniform(-0.7, 0.7)) * g.h);
                y.push((j as f64 + r.uniform(-0.7, 0.7)) * g.h);
            }
        }
        for bc in [Boundary::Free, Boundary::Periodic] {
            let (ax, ay) = (
                Axis::new(g.x0, g.h, g.nx, bc),
                Axis::new(g.y0, g.h, g.ny, bc),
            );
            let mut u = vec![0.0; x.len()];
            let mut v = vec![0.0; x.len()];
            m2p_2d(&g, bc, [&field, &field], &x, &y, [&mut u, &mut v]);
            for p in 0..x.len() {
                let [e] = gather_one_2d(ax, ay, &[&field[..]], ax.coord(x[p]), ay.coord(y[p]));
                assert!(
                    (u[p] - e).abs() < 1e-13,
                    "{bc:?} particle {p}: {} vs {e}",
                    u[p]
                );
                assert_eq!(u[p], v[p]);
            }
        }
        let q: Vec<f64> = (0..x.len()).map(|_| r.uniform(-1.0, 1.0)).collect();
        let mut out = vec![0.0; g.len()];
        let mut p2m = P2m::new();
        p2m.p2m_2d(&g, Boundary::Periodic, &x, &y, &q, &mut out);
        let m = out.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert_eq!(p2m.max_abs(), m);
    }

    /// Particles on lattice nodes: the direct read equals the M2P, also for
    /// nodes outside a free grid (zero) and wrapped periodic ones.
    #[test]
    fn m2p_at_nodes_equals_m2p_on_the_lattice() {
        let mut r = SplitMix64::new(8);
        let h = 0.05;
        let g = GridSpec2::new(-40.0 * h, 10.0 * h, h, 48, 40);
        let field: Vec<f64> = (0..g.len()).map(|_| r.uniform(-1.0, 1.0)).collect();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for j in -3..g.ny as i64 + 3 {
            for i in -3..g.nx as i64 + 3 {
                x.push(g.x0 + i as f64 * h);
                y.push(g.y0 + j as f64 * h);
            }
        }
        x.push(f64::NAN);
        y.push(0.0);
        for bc in [Boundary::Free, Boundary::Periodic] {
            let mut a = vec![0.0; x.len()];
            let mut b = vec![0.0; x.len()];
            m2p_2d(&g, bc, [&field], &x, &y, [&mut a]);
            m2p_2d_at_nodes(&g, bc, [&field], &x, &y, [&mut b]);
            let n = x.len() - 1;
            for p in 0..n {
                assert!(
                    (a[p] - b[p]).abs() < 1e-13,
                    "{bc:?} node {p}: {} vs {}",
                    a[p],
                    b[p]
                );
            }
            assert!(b[n].is_nan());
        }
    }

    #[test]
    fn p2m_is_independent_of_thread_count() {
        let g = GridSpec2::new(0.0, 0.0, 0.01, 256, 200);
        let (x, y, q) = random_particles(50_000, 0.05, 1.9, 5);
        let mut a = vec![0.0; g.len()];
        let mut b = vec![0.0; g.len()];
        P2m::new().p2m_2d(&g, Boundary::Free, &x, &y, &q, &mut a);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        pool.install(|| P2m::new().p2m_2d(&g, Boundary::Free, &x, &y, &q, &mut b));
        assert!(
            a == b,
            "P2M must be bitwise deterministic across thread counts"
        );
    }

    #[test]
    fn p2m_conserves_moments_to_round_off() {
        let g = GridSpec2::new(-2.0, -2.0, 0.05, 100, 90);
        let (x, y, q) = random_particles(20_000, -1.5, 2.0, 3);
        let mut out = vec![0.0; g.len()];
        assert_eq!(
            P2m::new().p2m_2d(&g, Boundary::Free, &x, &y, &q, &mut out),
            0
        );
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for j in 0..g.ny {
            for i in 0..g.nx {
                let (a, b) = g.node(i, j);
                xs.push(a);
                ys.push(b);
            }
        }
        let mp = moments(&x, &y, &q);
        let mg = moments(&xs, &ys, &out);
        let scale: f64 = q.iter().map(|v| v.abs()).sum::<f64>() * 4.0;
        for k in 0..6 {
            assert!(
                (mp[k] - mg[k]).abs() < 1e-12 * scale,
                "moment {k}: particles {} grid {}",
                mp[k],
                mg[k]
            );
        }
    }

    #[test]
    fn m2p_reproduces_quadratics_and_matches_p2m_adjoint() {
        let g = GridSpec2::new(-1.0, -1.0, 0.1, 30, 30);
        let quad =
            |x: f64, y: f64| 1.0 + 0.5 * x - 0.25 * y + 0.3 * x * x - 0.7 * x * y + 0.2 * y * y;
        let field: Vec<f64> = (0..g.len())
            .map(|k| {
                let (a, b) = g.node(k % g.nx, k / g.nx);
                quad(a, b)
            })
            .collect();
        let (x, y, q) = random_particles(2000, -0.8, 1.7, 9);
        let mut out = vec![0.0; x.len()];
        m2p_2d(&g, Boundary::Free, [&field], &x, &y, [&mut out]);
        for p in 0..x.len() {
            assert!(
                (out[p] - quad(x[p], y[p])).abs() < 1e-12,
                "quadratic at particle {p}"
            );
        }
        // Adjointness: <P2M q, f>_grid == <q, M2P f>_particles.
        let mut grid = vec![0.0; g.len()];
        P2m::new().p2m_2d(&g, Boundary::Free, &x, &y, &q, &mut grid);
        let lhs: f64 = grid.iter().zip(&field).map(|(a, b)| a * b).sum();
        let rhs: f64 = q.iter().zip(&out).map(|(a, b)| a * b).sum();
        assert!(
            (lhs - rhs).abs() < 1e-10 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }

    #[test]
    fn far_and_non_finite_particles_are_handled() {
        let g = GridSpec2::new(0.0, 0.0, 0.1, 10, 10);
        let f = vec![1.0; g.len()];
        let x = [0.5, 1e300, f64::NAN, -1e20, 0.05];
        let y = [0.5, 0.5, 0.5, 0.5, 0.5];
        let mut o = [0.0; 5];
        m2p_2d(&g, Boundary::Free, [&f], &x, &y, [&mut o]);
        assert!((o[0] - 1.0).abs() < 1e-14 && o[1] == 0.0 && o[2].is_nan() && o[3] == 0.0);
        // s = 0.5: node -1 (weight M4'(1.5) = -1/16) is outside and dropped.
        assert!(
            (o[4] - 1.0625).abs() < 1e-14,
            "clipped stencil at the edge: {}",
            o[4]
        );
        let mut out = vec![0.0; g.len()];
        let bad = P2m::new().p2m_2d(&g, Boundary::Free, &x, &y, &[1.0; 5], &mut out);
        assert_eq!(bad, 4);
        let mut pp = vec![0.0; g.len()];
        let bad = P2m::new().p2m_2d(&g, Boundary::Periodic, &x, &y, &[1.0; 5], &mut pp);
        assert_eq!(
            bad, 3,
            "NaN and absurdly far particles are dropped on a periodic grid"
        );
        let mut o = [0.0; 5];
        m2p_2d(&g, Boundary::Periodic, [&f], &x, &y, [&mut o]);
        assert!(o[1].is_nan() && o[2].is_nan() && o[3].is_nan() && (o[4] - 1.0).abs() < 1e-14);
    }

    #[test]
    fn periodic_m2p_wraps() {
        let n = 32;
        let g = GridSpec2::periodic_box(0.0, 0.0, 1.0, 1.0, n, n);
        let tau = std::f64::consts::TAU;
        let field: Vec<f64> = (0..g.len())
            .map(|k| {
                let (a, b) = g.node(k % n, k / n);
                (tau * a).sin() * (tau * b).cos()
            })
            .collect();
        let x = [0.999, -0.01, 3.4, 0.5];
        let y = [0.001, 0.98, -2.3, 0.25];
        let mut u = [0.0; 4];
        let mut u2 = [0.0; 4];
        m2p_2d(
            &g,
            Boundary::Periodic,
            [&field, &field],
            &x,
            &y,
            [&mut u, &mut u2],
        );
        for p in 0..4 {
            let exact = (tau * x[p]).sin() * (tau * y[p]).cos();
            assert!((u[p] - exact).abs() < 2e-3, "p={p}: {} vs {exact}", u[p]);
            assert_eq!(u[p], u2[p]);
        }
    }

    #[test]
    fn one_and_three_dimensional_transfers_conserve_moments() {
        // 1D, periodic and free.
        let mut r = SplitMix64::new(21);
        let x: Vec<f64> = (0..500).map(|_| r.uniform(0.3, 2.6)).collect();
        let q: Vec<f64> = (0..500).map(|_| r.uniform(-1.0, 1.0)).collect();
        let g1 = GridSpec1::new(0.0, 0.05, 60);
        let mut p2m = P2m::new();
        let mut out = vec![0.0; 60];
        for bc in [Boundary::Free, Boundary::Periodic] {
            assert_eq!(p2m.p2m_1d(&g1, bc, &x, &q, &mut out), 0);
            for m in 0..3 {
                let mp: f64 = x.iter().zip(&q).map(|(a, w)| w * a.powi(m)).sum();
                let mg: f64 = (0..60).map(|i| out[i] * (i as f64 * 0.05).powi(m)).sum();
                assert!(
                    (mp - mg).abs() < 1e-11,
                    "1D {bc:?} moment {m}: {mp} vs {mg}"
                );
            }
            let f: Vec<f64> = (0..60)
                .map(|i| {
                    let t = i as f64 * 0.05;
                    2.0 - t + 0.5 * t * t
                })
                .collect();
            let mut v = vec![0.0; x.len()];
            m2p_1d(&g1, bc, &f, &x, &mut v);
            for p in 0..x.len() {
                let t = x[p];
                assert!((v[p] - (2.0 - t + 0.5 * t * t)).abs() < 1e-12);
            }
        }
        // 3D free: moments and parallel-vs-naive at a few nodes.
        let g3 = GridSpec3::new([0.0, 0.0, 0.0], 0.1, [20, 18, 22]);
        let n = 3000;
        let px: Vec<f64> = (0..n).map(|_| r.uniform(0.3, 1.6)).collect();
        let py: Vec<f64> = (0..n).map(|_| r.uniform(0.3, 1.4)).collect();
        let pz: Vec<f64> = (0..n).map(|_| r.uniform(0.3, 1.8)).collect();
        let pq: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let mut g = vec![0.0; g3.len()];
        assert_eq!(
            p2m.p2m_3d(&g3, Boundary::Free, &px, &py, &pz, &pq, &mut g),
            0
        );
        let mut mp = [0.0; 4];
        let mut mg = [0.0; 4];
        for p in 0..n {
            mp[0] += pq[p];
            mp[1] += pq[p] * px[p] * py[p];
            mp[2] += pq[p] * pz[p] * pz[p];
            mp[3] += pq[p] * py[p];
        }
        for k in 0..g3.nz {
            for j in 0..g3.ny {
                for i in 0..g3.nx {
                    let w = g[g3.index(i, j, k)];
                    let (a, b, c) = (i as f64 * 0.1, j as f64 * 0.1, k as f64 * 0.1);
                    mg[0] += w;
                    mg[1] += w * a * b;
                    mg[2] += w * c * c;
                    mg[3] += w * b;
                }
            }
        }
        for k in 0..4 {
            assert!(
                (mp[k] - mg[k]).abs() < 1e-11,
                "3D moment {k}: {} vs {}",
                mp[k],
                mg[k]
            );
        }
        for &(i, j, k) in &[(5usize, 7usize, 9usize), (3, 3, 3), (10, 12, 15)] {
            let naive: f64 = (0..n)
                .map(|p| {
                    pq[p]
                        * m4::m4((px[p] - i as f64 * 0.1) / 0.1)
                        * m4::m4((py[p] - j as f64 * 0.1) / 0.1)
                        * m4::m4((pz[p] - k as f64 * 0.1) / 0.1)
                })
                .sum();
            assert!((naive - g[g3.index(i, j, k)]).abs() < 1e-12);
        }
        // A lattice-aligned covering grid deposits everything.
        let gc = GridSpec3::covering(&px, &py, &pz, 0.07, 2).unwrap();
        let mut gcd = vec![0.0; gc.len()];
        assert_eq!(
            p2m.p2m_3d(&gc, Boundary::Free, &px, &py, &pz, &pq, &mut gcd),
            0
        );
        let tot: f64 = gcd.iter().sum();
        assert!(
            (tot - mp[0]).abs() < 1e-11,
            "3D covering total {tot} vs {}",
            mp[0]
        );
        // 3D periodic: total weight is conserved and M2P reproduces constants.
        let gp = GridSpec3::new([0.0, 0.0, 0.0], 0.25, [8, 8, 8]);
        let mut gg = vec![0.0; gp.len()];
        assert_eq!(
            p2m.p2m_3d(&gp, Boundary::Periodic, &px, &py, &pz, &pq, &mut gg),
            0
        );
        let tot: f64 = gg.iter().sum();
        assert!(
            (tot - mp[0]).abs() < 1e-11,
            "3D periodic total {tot} vs {}",
            mp[0]
        );
        let ones = vec![1.0; gp.len()];
        let mut o = vec![0.0; n];
        m2p_3d(&gp, Boundary::Periodic, [&ones], [&px, &py, &pz], [&mut o]);
        assert!(o.iter().all(|v| (v - 1.0).abs() < 1e-14));
    }
}
