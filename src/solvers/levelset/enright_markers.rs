//! Escaped-marker correction of the grid level set (Enright, Fedkiw,
//! Ferziger & Mitchell 2002, "A hybrid particle level set method for
//! improved interface capturing", J. Comput. Phys. 183).
//!
//! The band particles are remeshed every step, so whatever the grid cannot
//! hold (a filament thinner than about a cell) is lost with them. Markers
//! are a second, never-remeshed population: each carries a sign (the side
//! it was seeded on) and a radius `r = clamp(s phi, r_min, r_max)`, and is
//! moved with the same flow. A marker found on the wrong side of the grid's
//! interface by more than its radius (`s phi(x_p) < -r`) has "escaped": the
//! grid lost volume there. Each escaped marker's sphere `s (r - |x - x_p|)`
//! then corrects the corners of its cell (positive markers raise `phi` by a
//! max, negative ones lower it by a min, and the smaller magnitude wins),
//! after the remeshing and again after the reinitialisation.
//!
//! Seeding: `per_cell` markers at random points of every cell within
//! `BAND_MAX` cells of the interface, attracted along the normal towards a
//! random level in `[BAND_MIN, BAND_MAX] h` on their side; cells short of
//! markers are refilled, and markers that left the band are dropped, every
//! `reseed_every` steps (escaped markers are kept while in the band).
//!
//! Cost per step: one multilinear sample (4 or 8 nodes) per marker for the
//! escape test, twice, and one for the radius update, parallel; the
//! corrections visit 2^d nodes per escaped marker, sequentially (escaped
//! markers are few). Reseeding: one pass over the markers and the cells,
//! and up to `ATTRACTION_STEPS` samples per new marker, sequential (the
//! random stream keeps runs reproducible).
use rayon::prelude::*;

use crate::core::rng::SplitMix64;

/// Markers are seeded where `s phi` is in `[BAND_MIN, BAND_MAX] h`.
pub const BAND_MIN: f64 = 0.1;
/// See [`BAND_MIN`].
pub const BAND_MAX: f64 = 3.0;
/// Radii are clamped to `[R_MIN, R_MAX] h`.
pub const R_MIN: f64 = 0.1;
/// See [`R_MIN`].
pub const R_MAX: f64 = 0.5;
/// Newton-like attraction steps towards a marker's target level.
const ATTRACTION_STEPS: usize = 15;
/// Seed of the markers' random stream.
const SEED: u64 = 0x5eed_2002;

/// The node grid the markers sample and correct: `n` nodes per axis
/// (`n[2] = 1` in 2D), node `i = ix + n0 (iy + n1 iz)` at `origin + h c`.
#[derive(Debug, Clone, Copy)]
pub struct Grid {
    pub n: [usize; 3],
    pub origin: [f64; 3],
    pub h: f64,
    pub dim: usize,
}

impl Grid {
    /// The lower-corner node coordinates of the cell holding `x` and the
    /// local coordinates in `[0, 1]`; `None` outside the grid.
    #[inline]
    fn locate(&self, x: [f64; 3]) -> Option<([usize; 3], [f64; 3])> {
        let mut c = [0; 3];
        let mut f = [0.0; 3];
        for a in 0..self.dim {
            let s = (x[a] - self.origin[a]) / self.h;
            let top = (self.n[a] - 1) as f64;
            if !(0.0..=top).contains(&s) {
                return None;
            }
            // s >= 0, so truncation is the floor.
            let i = (s as usize).min(self.n[a] - 2);
            c[a] = i;
            f[a] = s - i as f64;
        }
        Some((c, f))
    }

    #[inline]
    fn node(&self, c: [usize; 3]) -> usize {
        c[0] + self.n[0] * (c[1] + self.n[1] * c[2])
    }

    /// Number of cells.
    fn cells(&self) -> usize {
        (0..self.dim).map(|a| self.n[a] - 1).product()
    }

    #[inline]
    fn cell_index(&self, c: [usize; 3]) -> usize {
        c[0] + (self.n[0] - 1) * (c[1] + (self.n[1] - 1) * c[2])
    }

    /// The corner `k` (bit `a` set: upper node on axis `a`) of cell `c`.
    #[inline]
    fn corner(&self, c: [usize; 3], k: usize) -> [usize; 3] {
        std::array::from_fn(|a| c[a] + ((k >> a) & 1))
    }

    /// The multilinear interpolant of `phi` at `x` and its gradient.
    #[inline]
    fn sample(&self, phi: &[f64], x: [f64; 3]) -> Option<(f64, [f64; 3])> {
        let (c, f) = self.locate(x)?;
        let (nx, ny) = (self.n[0], self.n[1]);
        let i = self.node(c);
        let (fx, fy) = (f[0], f[1]);
        let inv_h = 1.0 / self.h;
        // Bilinear on the z face from node k: value and h times its x, y
        // derivatives.
        let face = |k: usize| {
            let (p00, p10, p01, p11) = (phi[k], phi[k + 1], phi[k + nx], phi[k + nx + 1]);
            let (bot, top) = (p00 + fx * (p10 - p00), p01 + fx * (p11 - p01));
            let gx = (1.0 - fy) * (p10 - p00) + fy * (p11 - p01);
            (bot + fy * (top - bot), gx, top - bot)
        };
        let (v0, gx0, gy0) = face(i);
        if self.dim == 2 {
            return Some((v0, [gx0 * inv_h, gy0 * inv_h, 0.0]));
        }
        // Trilinear: the two z faces, then along z.
        let fz = f[2];
        let (v1, gx1, gy1) = face(i + nx * ny);
        Some((
            v0 + fz * (v1 - v0),
            [
                (gx0 + fz * (gx1 - gx0)) * inv_h,
                (gy0 + fz * (gy1 - gy0)) * inv_h,
                (v1 - v0) * inv_h,
            ],
        ))
    }
}

/// The marker population (structure of arrays; `pos[2]` empty in 2D).
#[derive(Debug)]
pub struct Markers {
    pub pos: [Vec<f64>; 3],
    /// +1 or -1: the side each marker was seeded on.
    sign: Vec<f64>,
    /// Radius, in length units.
    radius: Vec<f64>,
    per_cell: usize,
    rng: SplitMix64,
    /// Scratch: the grid `phi` at each marker (NaN outside the grid).
    at: Vec<f64>,
    /// Scratch: escaped markers, touched nodes, their max/min candidates,
    /// a touched flag per node and a marker count per cell.
    escaped: Vec<usize>,
    touched: Vec<usize>,
    plus: Vec<f64>,
    minus: Vec<f64>,
    flag: Vec<bool>,
    count: Vec<u32>,
}

impl Markers {
    /// Markers seeded around the interface of `phi`.
    pub fn new(grid: &Grid, phi: &[f64], per_cell: usize) -> Self {
        let len = phi.len();
        let mut m = Markers {
            pos: [Vec::new(), Vec::new(), Vec::new()],
            sign: Vec::new(),
            radius: Vec::new(),
            per_cell,
            rng: SplitMix64::new(SEED),
            at: Vec::new(),
            escaped: Vec::new(),
            touched: Vec::new(),
            plus: vec![0.0; len],
            minus: vec![0.0; len],
            flag: vec![false; len],
            count: vec![0; grid.cells()],
        };
        m.sample_all(grid, phi);
        m.reseed(grid, phi);
        m
    }

    /// Number of markers.
    pub fn len(&self) -> usize {
        self.sign.len()
    }

    /// Position of marker `p` (`z = 0` in 2D).
    #[inline]
    fn position(&self, p: usize, dim: usize) -> [f64; 3] {
        let z = if dim == 3 { self.pos[2][p] } else { 0.0 };
        [self.pos[0][p], self.pos[1][p], z]
    }

    /// Samples the grid at every marker into `at` (NaN outside). Parallel.
    fn sample_all(&mut self, grid: &Grid, phi: &[f64]) {
        let np = self.sign.len();
        self.at.resize(np, 0.0);
        let mut at = std::mem::take(&mut self.at);
        at.par_iter_mut().enumerate().for_each(|(p, v)| {
            *v = grid
                .sample(phi, self.position(p, grid.dim))
                .map_or(f64::NAN, |s| s.0);
        });
        self.at = at;
    }

    /// Corrects `phi` with the escaped markers' spheres; returns how many
    /// escaped.
    pub fn correct(&mut self, grid: &Grid, phi: &mut [f64]) -> usize {
        self.sample_all(grid, phi);
        let (at, sign, radius) = (&self.at, &self.sign, &self.radius);
        self.escaped.clear();
        self.escaped.par_extend(
            (0..at.len())
                .into_par_iter()
                .filter(|&p| sign[p] * at[p] < -radius[p]),
        );
        for &p in &self.escaped {
            let x = self.position(p, grid.dim);
            let Some((c, _)) = grid.locate(x) else {
                continue;
            };
            let (s, r) = (self.sign[p], self.radius[p]);
            for k in 0..1usize << grid.dim {
                let cn = grid.corner(c, k);
                let i = grid.node(cn);
                let mut d2 = 0.0;
                for a in 0..grid.dim {
                    let dx = grid.origin[a] + cn[a] as f64 * grid.h - x[a];
                    d2 += dx * dx;
                }
                let v = s * (r - d2.sqrt());
                if !self.flag[i] {
                    self.flag[i] = true;
                    self.plus[i] = phi[i];
                    self.minus[i] = phi[i];
                    self.touched.push(i);
                }
                if s > 0.0 {
                    self.plus[i] = self.plus[i].max(v);
                } else {
                    self.minus[i] = self.minus[i].min(v);
                }
            }
        }
        for &i in &self.touched {
            let (a, b) = (self.plus[i], self.minus[i]);
            phi[i] = if a.abs() <= b.abs() { a } else { b };
            self.flag[i] = false;
        }
        self.touched.clear();
        self.escaped.len()
    }

    /// After a step's reinitialisation: sets every marker on its own side
    /// to `r = clamp(s phi, r_min, r_max)` (escaped markers keep their
    /// radius), parallel; then, with `reseed`, [`Markers::reseed`]s from
    /// the same samples.
    pub fn update(&mut self, grid: &Grid, phi: &[f64], reseed: bool) {
        self.sample_all(grid, phi);
        let (lo, hi) = (R_MIN * grid.h, R_MAX * grid.h);
        let (at, sign) = (&self.at, &self.sign);
        self.radius.par_iter_mut().enumerate().for_each(|(p, r)| {
            let d = sign[p] * at[p];
            if d >= 0.0 {
                *r = d.clamp(lo, hi);
            }
        });
        if reseed {
            self.reseed(grid, phi);
        }
    }

    /// Drops the markers outside the grid or farther than `BAND_MAX + 1`
    /// cells from the interface, then fills every cell within `BAND_MAX`
    /// cells of it up to `per_cell` markers. `at` must hold the samples of
    /// `phi` ([`Markers::sample_all`]).
    fn reseed(&mut self, grid: &Grid, phi: &[f64]) {
        let h = grid.h;
        let three = grid.dim == 3;
        let keep_within = (BAND_MAX + 1.0) * h;
        // Compact in place, counting the kept markers per cell.
        self.count.iter_mut().for_each(|c| *c = 0);
        let mut k = 0;
        for p in 0..self.sign.len() {
            let a = self.at[p];
            // NaN (outside the grid) is dropped too.
            if a.is_nan() || a.abs() > keep_within {
                continue;
            }
            let x = self.position(p, grid.dim);
            let Some((c, _)) = grid.locate(x) else {
                continue;
            };
            self.count[grid.cell_index(c)] += 1;
            for d in 0..grid.dim {
                self.pos[d][k] = self.pos[d][p];
            }
            self.sign[k] = self.sign[p];
            self.radius[k] = self.radius[p];
            k += 1;
        }
        for d in 0..grid.dim {
            self.pos[d].truncate(k);
        }
        self.sign.truncate(k);
        self.radius.truncate(k);
        // Refill the cells near the interface.
        let seed_within = BAND_MAX * h;
        let nc = [
            grid.n[0] - 1,
            grid.n[1] - 1,
            if three { grid.n[2] - 1 } else { 1 },
        ];
        for cz in 0..nc[2] {
            for cy in 0..nc[1] {
                for cx in 0..nc[0] {
                    let c = [cx, cy, cz];
                    let have = self.count[grid.cell_index(c)] as usize;
                    if have >= self.per_cell {
                        continue;
                    }
                    let near = (0..1usize << grid.dim)
                        .any(|k| phi[grid.node(grid.corner(c, k))].abs() < seed_within);
                    if near {
                        for _ in have..self.per_cell {
                            self.seed_one(grid, phi, c);
                        }
                    }
                }
            }
        }
    }

    /// One marker at a random point of cell `c`, attracted along the normal
    /// to a random level of its side; dropped if it does not get there.
    fn seed_one(&mut self, grid: &Grid, phi: &[f64], c: [usize; 3]) {
        let h = grid.h;
        let mut x = [0.0; 3];
        for (a, xa) in x.iter_mut().enumerate().take(grid.dim) {
            *xa = grid.origin[a] + (c[a] as f64 + self.rng.next_f64()) * h;
        }
        let Some((p0, _)) = grid.sample(phi, x) else {
            return;
        };
        let s = if p0 >= 0.0 { 1.0 } else { -1.0 };
        let goal = s * self.rng.uniform(BAND_MIN, BAND_MAX) * h;
        for _ in 0..ATTRACTION_STEPS {
            let Some((p, g)) = grid.sample(phi, x) else {
                return;
            };
            let d = s * p;
            if (BAND_MIN * h..=BAND_MAX * h).contains(&d) {
                for (pos, &xa) in self.pos.iter_mut().zip(&x).take(grid.dim) {
                    pos.push(xa);
                }
                self.sign.push(s);
                self.radius.push(d.clamp(R_MIN * h, R_MAX * h));
                return;
            }
            let gn = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if gn < 1e-12 {
                return;
            }
            for (xa, &ga) in x.iter_mut().zip(&g).take(grid.dim) {
                *xa += (goal - p) * ga / gn;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle_grid(n: usize, r: f64) -> (Grid, Vec<f64>) {
        let h = 1.0 / (n - 1) as f64;
        let grid = Grid {
            n: [n, n, 1],
            origin: [0.0; 3],
            h,
            dim: 2,
        };
        let phi = (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f64 * h, (i / n) as f64 * h);
                ((x - 0.5).hypot(y - 0.5)) - r
            })
            .collect();
        (grid, phi)
    }

    #[test]
    fn sampling_reproduces_linear_fields_and_their_gradient() {
        let n = 9;
        let grid = Grid {
            n: [n, n, n],
            origin: [-1.0, 0.0, 2.0],
            h: 0.25,
            dim: 3,
        };
        let f = |x: [f64; 3]| 0.3 * x[0] - 1.2 * x[1] + 2.0 * x[2] + 0.7;
        let phi: Vec<f64> = (0..n * n * n)
            .map(|i| {
                let c = [i % n, (i / n) % n, i / (n * n)];
                f(std::array::from_fn(|a| {
                    grid.origin[a] + c[a] as f64 * grid.h
                }))
            })
            .collect();
        let x = [-0.37, 1.11, 3.02];
        let (v, g) = grid.sample(&phi, x).unwrap();
        assert!((v - f(x)).abs() < 1e-12);
        for (a, e) in [0.3, -1.2, 2.0].iter().enumerate() {
            assert!((g[a] - e).abs() < 1e-12, "{g:?}");
        }
        assert!(grid.sample(&phi, [-1.1, 1.0, 3.0]).is_none());
        // The 2D path, on the z = 0 plane of the same field.
        let plane = Grid {
            dim: 2,
            n: [n, n, 1],
            ..grid
        };
        let f2 = |x: [f64; 3]| f([x[0], x[1], grid.origin[2]]);
        let x = [0.61, 0.07, 0.0];
        let (v, g) = plane.sample(&phi[..n * n], x).unwrap();
        assert!((v - f2(x)).abs() < 1e-12);
        assert!(
            (g[0] - 0.3).abs() < 1e-12 && (g[1] + 1.2).abs() < 1e-12,
            "{g:?}"
        );
    }

    #[test]
    fn seeded_markers_sit_on_their_side_within_the_band() {
        let (grid, phi) = circle_grid(65, 0.25);
        let m = Markers::new(&grid, &phi, 16);
        let h = grid.h;
        assert!(m.len() > 1000, "{}", m.len());
        let mut sides = [0, 0];
        for p in 0..m.len() {
            let d = (m.pos[0][p] - 0.5).hypot(m.pos[1][p] - 0.5) - 0.25;
            // The bilinear interpolant of a distance is within h^2/r of it.
            assert!(
                m.sign[p] * d > BAND_MIN * h - h * h / 0.25 * 2.0
                    && m.sign[p] * d < BAND_MAX * h + h,
                "marker {p} at level {d}, sign {}",
                m.sign[p]
            );
            assert!(m.radius[p] >= R_MIN * h && m.radius[p] <= R_MAX * h);
            sides[usize::from(m.sign[p] > 0.0)] += 1;
        }
        // Both sides are seeded, about equally.
        let ratio = sides[0] as f64 / sides[1] as f64;
        assert!(ratio > 0.7 && ratio < 1.3, "{sides:?}");
    }

    #[test]
    fn an_escaped_marker_restores_the_grid_around_it() {
        let (grid, mut phi) = circle_grid(33, 0.25);
        let mut m = Markers::new(&grid, &phi, 4);
        let before = phi.clone();
        // No marker has escaped from the field it was seeded in.
        assert_eq!(m.correct(&grid, &mut phi), 0);
        assert_eq!(phi, before);
        // Erase a notch of the disk: nodes near (0.5, 0.25) become outside.
        let h = grid.h;
        for (i, p) in phi.iter_mut().enumerate() {
            let (x, y) = ((i % 33) as f64 * h, (i / 33) as f64 * h);
            if (x - 0.5).hypot(y - 0.3) < 0.06 {
                *p = p.abs().max(0.5 * h);
            }
        }
        let erased = phi.iter().filter(|p| **p < 0.0).count();
        let escaped = m.correct(&grid, &mut phi);
        assert!(escaped > 0);
        let restored = phi.iter().filter(|p| **p < 0.0).count();
        assert!(
            restored > erased,
            "{escaped} escaped markers restored {} of the erased inside nodes",
            restored - erased
        );
        // Nodes far from the notch are untouched.
        for (i, (a, b)) in phi.iter().zip(&before).enumerate() {
            let (x, y) = ((i % 33) as f64 * h, (i / 33) as f64 * h);
            if (x - 0.5).hypot(y - 0.3) > 0.06 + 2.0 * h {
                assert_eq!(a, b, "node {i}");
            }
        }
    }
}
