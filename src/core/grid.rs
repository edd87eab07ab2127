//! Regular Cartesian grids (node-centred), x-fastest indexing.
//!
//! Node `(i, j)` of a 2D grid sits at `(x0 + i h, y0 + j h)` and is stored at
//! `i + nx * j`. Free-space grids are always *lattice aligned*: their origin is
//! an integer multiple of `h`, so that grids rebuilt every step to follow the
//! vorticity (growing, moving) share nodes with each other and with the
//! remeshing lattice. That keeps remeshed particles exactly on nodes of the
//! next step's grid, where M4' is the identity.

/// Geometry of a 1D node-centred grid: node `i` at `x0 + i h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridSpec1 {
    /// Position of node 0.
    pub x0: f64,
    /// Spacing.
    pub h: f64,
    /// Number of nodes.
    pub n: usize,
}

impl GridSpec1 {
    /// Grid of `n` nodes from `x0` with spacing `h > 0`.
    pub fn new(x0: f64, h: f64, n: usize) -> Self {
        assert!(h > 0.0 && h.is_finite(), "grid spacing must be positive");
        Self { x0, h, n }
    }
}

/// Geometry of a 2D node-centred grid (no data).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridSpec2 {
    /// Coordinates of node (0, 0), x.
    pub x0: f64,
    /// Coordinates of node (0, 0), y.
    pub y0: f64,
    /// Spacing (equal in x and y).
    pub h: f64,
    /// Nodes along x (fastest index).
    pub nx: usize,
    /// Nodes along y.
    pub ny: usize,
}

impl GridSpec2 {
    /// Grid of `nx * ny` nodes from `(x0, y0)` with spacing `h > 0`.
    pub fn new(x0: f64, y0: f64, h: f64, nx: usize, ny: usize) -> Self {
        assert!(h > 0.0 && h.is_finite(), "grid spacing must be positive");
        Self { x0, y0, h, nx, ny }
    }

    /// Periodic box `[x0, x0 + nx h) x [y0, y0 + ny h)`.
    pub fn periodic_box(x0: f64, y0: f64, lx: f64, ly: f64, nx: usize, ny: usize) -> Self {
        let h = lx / nx as f64;
        assert!(
            ((ly / ny as f64) - h).abs() <= 1e-12 * h,
            "periodic box needs equal spacing in x and y: {} vs {}",
            h,
            ly / ny as f64
        );
        Self::new(x0, y0, h, nx, ny)
    }

    /// Number of nodes.
    #[inline]
    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    /// True when the grid has no node.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of node (i, j).
    #[inline]
    pub fn index(&self, i: usize, j: usize) -> usize {
        i + self.nx * j
    }

    /// Position of node (i, j).
    #[inline]
    pub fn node(&self, i: usize, j: usize) -> (f64, f64) {
        (self.x0 + i as f64 * self.h, self.y0 + j as f64 * self.h)
    }

    /// Extent of a periodic box built on this grid.
    #[inline]
    pub fn lengths(&self) -> (f64, f64) {
        (self.nx as f64 * self.h, self.ny as f64 * self.h)
    }

    /// Smallest lattice-aligned grid of spacing `h` whose nodes cover the
    /// bounding box `[xmin, xmax] x [ymin, ymax]` plus `margin` cells on every
    /// side, with `nx`, `ny` rounded up to FFT-friendly sizes (see
    /// [`fft_friendly_size`]) so that grids that follow moving vorticity keep
    /// the same size (and cached FFT plans) for many steps.
    ///
    /// Returns `None` for an empty or non-finite box.
    pub fn covering_box(
        xmin: f64,
        xmax: f64,
        ymin: f64,
        ymax: f64,
        h: f64,
        margin: usize,
    ) -> Option<Self> {
        if !(xmin.is_finite() && xmax.is_finite() && ymin.is_finite() && ymax.is_finite()) {
            return None;
        }
        if xmax < xmin || ymax < ymin {
            return None;
        }
        let m = margin as f64;
        let i0 = (xmin / h).floor() - m;
        let j0 = (ymin / h).floor() - m;
        let i1 = (xmax / h).floor() + m + 1.0;
        let j1 = (ymax / h).floor() + m + 1.0;
        let nx_raw = (i1 - i0 + 1.0) as usize;
        let ny_raw = (j1 - j0 + 1.0) as usize;
        let nx = fft_friendly_size(nx_raw);
        let ny = fft_friendly_size(ny_raw);
        // Centre the padding added by rounding so that the margin grows on
        // both sides (keeps particles away from the edges symmetrically).
        let ex = ((nx - nx_raw) / 2) as f64;
        let ey = ((ny - ny_raw) / 2) as f64;
        Some(Self::new((i0 - ex) * h, (j0 - ey) * h, h, nx, ny))
    }

    /// Like [`GridSpec2::covering`], but with *sticky* sizes for grids that
    /// follow moving vorticity: while the particles (plus margin) fit into a
    /// grid of the `previous` size and fill at least half of it, that size
    /// is kept and only the (lattice-aligned) origin moves to centre them;
    /// otherwise the size becomes the FFT-friendly size of 1.25x the
    /// requirement. A free-space Poisson solver depends on the size only, so
    /// its plans and Green's function transform are reused while the size
    /// stays put, instead of being rebuilt whenever a patch grows by a few
    /// cells.
    pub fn covering_sticky(
        x: &[f64],
        y: &[f64],
        h: f64,
        margin: usize,
        previous: Option<(usize, usize)>,
    ) -> Option<Self> {
        let (xmin, xmax) = min_max(x)?;
        let (ymin, ymax) = min_max(y)?;
        Self::covering_sticky_box([xmin, xmax, ymin, ymax], h, margin, previous)
    }

    /// [`GridSpec2::covering_sticky`] of the bounding box
    /// `[xmin, xmax, ymin, ymax]` (for callers that found it while writing
    /// the positions); `None` if it is empty or not finite.
    pub fn covering_sticky_box(
        [xmin, xmax, ymin, ymax]: [f64; 4],
        h: f64,
        margin: usize,
        previous: Option<(usize, usize)>,
    ) -> Option<Self> {
        if !(xmin.is_finite() && xmax.is_finite() && ymin.is_finite() && ymax.is_finite()) {
            return None;
        }
        if xmax < xmin || ymax < ymin {
            return None;
        }
        let m = margin as f64;
        let i0 = (xmin / h).floor() - m;
        let j0 = (ymin / h).floor() - m;
        let nx_req = ((xmax / h).floor() + m + 1.0 - i0 + 1.0) as usize;
        let ny_req = ((ymax / h).floor() + m + 1.0 - j0 + 1.0) as usize;
        let choose = |req: usize, prev: Option<usize>| match prev {
            Some(p) if req <= p && 2 * req >= p => p,
            Some(_) => fft_friendly_size(req + req / 4),
            None => fft_friendly_size(req),
        };
        let nx = choose(nx_req, previous.map(|p| p.0));
        let ny = choose(ny_req, previous.map(|p| p.1));
        let ex = ((nx - nx_req) / 2) as f64;
        let ey = ((ny - ny_req) / 2) as f64;
        Some(Self::new((i0 - ex) * h, (j0 - ey) * h, h, nx, ny))
    }

    /// [`GridSpec2::covering_box`] of a particle set (parallel min/max).
    pub fn covering(x: &[f64], y: &[f64], h: f64, margin: usize) -> Option<Self> {
        let (xmin, xmax) = min_max(x)?;
        let (ymin, ymax) = min_max(y)?;
        Self::covering_box(xmin, xmax, ymin, ymax, h, margin)
    }

    /// Grid coordinate (position in cells from node 0) of a point.
    #[inline]
    pub fn coords(&self, x: f64, y: f64) -> (f64, f64) {
        let inv = 1.0 / self.h;
        ((x - self.x0) * inv, (y - self.y0) * inv)
    }
}

/// Geometry of a 3D node-centred grid, node `(i, j, k)` stored at
/// `i + nx (j + ny k)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridSpec3 {
    /// Node (0, 0, 0), x.
    pub x0: f64,
    /// Node (0, 0, 0), y.
    pub y0: f64,
    /// Node (0, 0, 0), z.
    pub z0: f64,
    /// Spacing.
    pub h: f64,
    /// Nodes along x (fastest).
    pub nx: usize,
    /// Nodes along y.
    pub ny: usize,
    /// Nodes along z (slowest).
    pub nz: usize,
}

impl GridSpec3 {
    /// Grid with node 0 at `origin`, spacing `h`, `n` nodes per axis.
    pub fn new(origin: [f64; 3], h: f64, n: [usize; 3]) -> Self {
        assert!(h > 0.0 && h.is_finite(), "grid spacing must be positive");
        Self {
            x0: origin[0],
            y0: origin[1],
            z0: origin[2],
            h,
            nx: n[0],
            ny: n[1],
            nz: n[2],
        }
    }

    /// Number of nodes.
    #[inline]
    pub fn len(&self) -> usize {
        self.nx * self.ny * self.nz
    }

    /// True when the grid has no node.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of node (i, j, k).
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.nx * (j + self.ny * k)
    }

    /// Lattice-aligned grid covering a particle set plus `margin` cells.
    pub fn covering(x: &[f64], y: &[f64], z: &[f64], h: f64, margin: usize) -> Option<Self> {
        let (a, b) = min_max(x)?;
        let (c, d) = min_max(y)?;
        let (e, f) = min_max(z)?;
        let m = margin as f64;
        let lo = [
            (a / h).floor() - m,
            (c / h).floor() - m,
            (e / h).floor() - m,
        ];
        let hi = [
            (b / h).floor() + m + 1.0,
            (d / h).floor() + m + 1.0,
            (f / h).floor() + m + 1.0,
        ];
        let n = [0, 1, 2].map(|k| fft_friendly_size((hi[k] - lo[k] + 1.0) as usize));
        Some(Self::new([lo[0] * h, lo[1] * h, lo[2] * h], h, n))
    }
}

/// Copies `scale * src` into `dst` where the two lattice-aligned grids (same
/// `h`, origins differing by whole cells) overlap, and zeroes the rest of
/// `dst`. Used to hand the remeshing lattice's nodal field to a velocity
/// grid of another extent without a P2M.
pub fn copy_lattice_window(
    src: &GridSpec2,
    src_data: &[f64],
    dst: &GridSpec2,
    dst_data: &mut [f64],
    scale: f64,
) {
    use rayon::prelude::*;
    assert_eq!(src_data.len(), src.len());
    assert_eq!(dst_data.len(), dst.len());
    assert!(
        (src.h - dst.h).abs() <= 1e-12 * src.h,
        "grids differ in spacing"
    );
    let di = ((dst.x0 - src.x0) / src.h).round() as i64;
    let dj = ((dst.y0 - src.y0) / src.h).round() as i64;
    // dst column i is src column i + di.
    let i_lo = (-di).clamp(0, dst.nx as i64) as usize;
    let i_hi = (src.nx as i64 - di).clamp(0, dst.nx as i64) as usize;
    dst_data
        .par_chunks_mut(dst.nx.max(1))
        .enumerate()
        .for_each(|(j, row)| {
            let sj = j as i64 + dj;
            if sj < 0 || sj >= src.ny as i64 || i_lo >= i_hi {
                row.fill(0.0);
                return;
            }
            let base = sj as usize * src.nx;
            row[..i_lo].fill(0.0);
            row[i_hi..].fill(0.0);
            let s0 = (i_lo as i64 + di) as usize;
            for (d, s) in row[i_lo..i_hi].iter_mut().zip(&src_data[base + s0..]) {
                *d = scale * s;
            }
        });
}

/// A 2D grid with one scalar field (`Vec<f64>`, x fastest).
#[derive(Clone, Debug)]
pub struct Grid2 {
    /// Geometry.
    pub spec: GridSpec2,
    /// Nodal values, `spec.index(i, j)`.
    pub data: Vec<f64>,
}

impl Grid2 {
    /// Zero-filled grid.
    pub fn zeros(spec: GridSpec2) -> Self {
        Self {
            spec,
            data: vec![0.0; spec.len()],
        }
    }

    /// Re-targets this grid to `spec`, reusing the allocation, and zeroes it.
    pub fn reset(&mut self, spec: GridSpec2) {
        self.spec = spec;
        self.data.clear();
        self.data.resize(spec.len(), 0.0);
    }

    /// Grid sampled from a function of the node position.
    pub fn from_fn(spec: GridSpec2, f: impl Fn(f64, f64) -> f64 + Sync) -> Self {
        use rayon::prelude::*;
        let mut data = vec![0.0; spec.len()];
        data.par_chunks_mut(spec.nx.max(1))
            .enumerate()
            .for_each(|(j, row)| {
                for (i, v) in row.iter_mut().enumerate() {
                    let (x, y) = spec.node(i, j);
                    *v = f(x, y);
                }
            });
        Self { spec, data }
    }
}

/// A 3D grid with one scalar field.
#[derive(Clone, Debug)]
pub struct Grid3 {
    /// Geometry.
    pub spec: GridSpec3,
    /// Nodal values, `spec.index(i, j, k)`.
    pub data: Vec<f64>,
}

impl Grid3 {
    /// Zero-filled grid.
    pub fn zeros(spec: GridSpec3) -> Self {
        Self {
            spec,
            data: vec![0.0; spec.len()],
        }
    }
}

/// Smallest `m >= max(n, 4)` that is even and of the form `2^a 3^b 5^c`.
///
/// RustFFT is fastest on such sizes, and coarse size classes mean that a
/// free-space grid following the vorticity changes size (and thus needs a new
/// FFT plan and Green's function transform) only rarely.
pub fn fft_friendly_size(n: usize) -> usize {
    let mut m = n.max(4);
    loop {
        if m.is_multiple_of(2) {
            let mut r = m;
            for p in [2, 3, 5] {
                while r.is_multiple_of(p) {
                    r /= p;
                }
            }
            if r == 1 {
                return m;
            }
        }
        m += 1;
    }
}

/// Parallel (min, max) of a slice; `None` if empty or if any value is NaN
/// or infinite.
pub fn min_max(v: &[f64]) -> Option<(f64, f64)> {
    use rayon::prelude::*;
    if v.is_empty() {
        return None;
    }
    let (lo, hi, finite) = v.par_chunks(1 << 16).map(min_max_finite).reduce(
        || (f64::INFINITY, f64::NEG_INFINITY, true),
        |a, b| (a.0.min(b.0), a.1.max(b.1), a.2 && b.2),
    );
    if finite {
        Some((lo, hi))
    } else {
        None
    }
}

/// `(min, max, all finite)` of a slice; lane-parallel so that it vectorises
/// (`x * 0` is NaN exactly for NaN and infinities).
pub fn min_max_finite(v: &[f64]) -> (f64, f64, bool) {
    let mut lo = [f64::INFINITY; 8];
    let mut hi = [f64::NEG_INFINITY; 8];
    let mut bad = [0.0f64; 8];
    let mut it = v.chunks_exact(8);
    for c in &mut it {
        for k in 0..8 {
            let x = c[k];
            lo[k] = if x < lo[k] { x } else { lo[k] };
            hi[k] = if x > hi[k] { x } else { hi[k] };
            bad[k] += x * 0.0;
        }
    }
    for &x in it.remainder() {
        lo[0] = if x < lo[0] { x } else { lo[0] };
        hi[0] = if x > hi[0] { x } else { hi[0] };
        bad[0] += x * 0.0;
    }
    let l = lo.iter().fold(f64::INFINITY, |a, &b| a.min(b));
    let h = hi.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    (l, h, bad.iter().all(|b| *b == 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fft_sizes_are_smooth_even_and_minimal() {
        assert_eq!(fft_friendly_size(1), 4);
        assert_eq!(fft_friendly_size(7), 8);
        assert_eq!(fft_friendly_size(11), 12);
        assert_eq!(fft_friendly_size(13), 16);
        assert_eq!(fft_friendly_size(1000), 1000);
        assert_eq!(fft_friendly_size(1001), 1024);
        assert_eq!(fft_friendly_size(1025), 1080);
    }

    #[test]
    fn covering_grid_is_lattice_aligned_and_has_margin() {
        let h = 0.1;
        let x = [0.33, -1.27, 2.01];
        let y = [5.0, 4.44, 6.93];
        let g = GridSpec2::covering(&x, &y, h, 4).unwrap();
        // Origin on the lattice.
        assert!(((g.x0 / h) - (g.x0 / h).round()).abs() < 1e-9);
        assert!(((g.y0 / h) - (g.y0 / h).round()).abs() < 1e-9);
        for (&px, &py) in x.iter().zip(&y) {
            let (sx, sy) = g.coords(px, py);
            assert!(sx >= 4.0 && sx < g.nx as f64 - 5.0, "sx {sx} nx {}", g.nx);
            assert!(sy >= 4.0 && sy < g.ny as f64 - 5.0, "sy {sy} ny {}", g.ny);
        }
        assert_eq!(g.nx % 2, 0);
        assert!(GridSpec2::covering(&[f64::NAN], &[0.0], h, 2).is_none());
        assert!(GridSpec2::covering(&[], &[], h, 2).is_none());
    }

    #[test]
    fn sticky_covering_keeps_size_while_particles_fit() {
        let h = 0.01;
        let x = [0.0, 1.0];
        let y = [0.0, 0.5];
        let g0 = GridSpec2::covering_sticky(&x, &y, h, 4, None).unwrap();
        assert_eq!(g0, GridSpec2::covering(&x, &y, h, 4).unwrap());
        // Slightly grown and moved: same size, origin still on the lattice.
        let x1 = [0.05, 1.06];
        let g1 = GridSpec2::covering_sticky(&x1, &y, h, 4, Some((g0.nx, g0.ny))).unwrap();
        assert_eq!((g1.nx, g1.ny), (g0.nx, g0.ny));
        assert!(((g1.x0 / h) - (g1.x0 / h).round()).abs() < 1e-9);
        for &px in &x1 {
            let (sx, _) = g1.coords(px, 0.0);
            assert!(sx >= 4.0 && sx < g1.nx as f64 - 5.0, "sx {sx}");
        }
        // Outgrown: 25% headroom.
        let x2 = [0.0, 1.5];
        let g2 = GridSpec2::covering_sticky(&x2, &y, h, 4, Some((g0.nx, g0.ny))).unwrap();
        assert!(g2.nx as f64 >= 1.25 * 159.0 && g2.ny == g0.ny, "{g2:?}");
        // Much smaller: shrinks.
        let x3 = [0.0, 0.2];
        let g3 = GridSpec2::covering_sticky(&x3, &y, h, 4, Some((g0.nx, g0.ny))).unwrap();
        assert!(g3.nx < g0.nx / 2, "{g3:?}");
    }

    #[test]
    fn lattice_window_copy_matches_sampling() {
        let h = 0.5;
        let f = |x: f64, y: f64| 1.0 + x - 2.0 * y;
        let a = GridSpec2::new(-2.0, 1.0, h, 9, 7);
        let b = GridSpec2::new(-1.0, 0.0, h, 10, 5);
        let ga = Grid2::from_fn(a, f);
        let mut out = vec![f64::NAN; b.len()];
        copy_lattice_window(&a, &ga.data, &b, &mut out, 2.0);
        for j in 0..b.ny {
            for i in 0..b.nx {
                let (x, y) = b.node(i, j);
                let inside = x >= a.x0
                    && x <= a.x0 + 8.0 * h + 1e-9
                    && y >= a.y0
                    && y <= a.y0 + 6.0 * h + 1e-9;
                let expect = if inside { 2.0 * f(x, y) } else { 0.0 };
                assert!((out[b.index(i, j)] - expect).abs() < 1e-12, "({i},{j})");
            }
        }
    }

    #[test]
    fn from_fn_uses_x_fastest_layout() {
        let s = GridSpec2::new(1.0, 2.0, 0.5, 3, 2);
        let g = Grid2::from_fn(s, |x, y| 10.0 * x + y);
        assert_eq!(g.data[s.index(2, 1)], 10.0 * 2.0 + 2.5);
        assert_eq!(g.data[1], 10.0 * 1.5 + 2.0);
    }
}
