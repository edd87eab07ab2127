//! Poisson solvers `lap(psi) = -omega` on 2D node-centred grids (x fastest),
//! with RustFFT/RealFFT:
//!
//! * [`PeriodicPoisson2`]: spectral solver on a periodic box; exact (to
//!   round-off) for every resolved Fourier mode. Also gives the velocity
//!   `u = dpsi/dy, v = -dpsi/dx` spectrally.
//! * [`FreeSpacePoisson2`]: unbounded-domain solver by the Hockney-Eastwood
//!   method: the free-space convolution `psi = G * omega`,
//!   `G(r) = -ln(r) / (2 pi)`, is computed exactly (for the discrete sum) as a
//!   cyclic convolution on a grid padded to twice the size in each direction,
//!   so no far-field boundary condition is needed and the grid only has to
//!   cover the vorticity (Koumoutsakos et al., section 2.2.2; Hockney &
//!   Eastwood, "Computer simulation using particles", 1988, ch. 6).
//!   The singular value `G(0)` is replaced by the cell average of `G` over
//!   the square cell `[-h/2, h/2]^2`, which makes the quadrature second order
//!   for smooth vorticity.
//!
//! Plans, the transformed Green's function and all work buffers are built
//! once per grid size (RustFFT plan/execute style); `solve_*` calls only
//! execute FFTs into owned scratch and allocate nothing. The free-space
//! solver for grids that follow the vorticity is cached per `(nx, ny, h)` in
//! [`FreeSpacePoissonCache`].
//!
//! Cost: periodic `psi` = one forward and one inverse real 2D FFT of size
//! `nx * ny`; periodic velocity = one forward and two inverse; free space =
//! one forward and one inverse real 2D FFT of size `2nx * 2ny` of which only
//! the `ny` non-zero input rows and the `ny` needed output rows are
//! transformed along x.

use crate::core::finite_difference::{curl_of_stream_function, FdOrder};
use crate::core::interpolation::Boundary;
use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};
use std::f64::consts::PI;
use std::sync::Arc;

/// Complex value type of the spectra.
pub type Complex = Complex64;

/// Columns transposed together (16 bytes each: a 128-byte line per row).
const TRANSPOSE_GROUP: usize = 8;

/// Real 2D FFT of an `nx * ny` array whose spectrum is stored transposed:
/// `spec[kx * ny + ky]`, `kx in 0..=nx/2`, so that the y transforms run on
/// contiguous memory. Rows beyond `rows_in` are implicitly zero (zero
/// padding) and only `rows_out` rows are produced by the inverse, which is
/// what the Hockney-Eastwood method needs.
struct Rfft2 {
    nx: usize,
    ny: usize,
    nkx: usize,
    r2c: Arc<dyn RealToComplex<f64>>,
    c2r: Arc<dyn ComplexToReal<f64>>,
    fwd: Arc<dyn Fft<f64>>,
    inv: Arc<dyn Fft<f64>>,
    /// Real work rows, `ny * nx`.
    rows: Vec<f64>,
    /// Row spectra, `ny * nkx`.
    rowspec: Vec<Complex>,
    /// One scratch buffer per parallel block.
    scratch: Vec<Vec<Complex>>,
}

impl Rfft2 {
    fn new(nx: usize, ny: usize) -> Self {
        assert!(nx >= 2 && ny >= 2);
        let mut rp = RealFftPlanner::<f64>::new();
        let mut cp = FftPlanner::<f64>::new();
        let r2c = rp.plan_fft_forward(nx);
        let c2r = rp.plan_fft_inverse(nx);
        let fwd = cp.plan_fft_forward(ny);
        let inv = cp.plan_fft_inverse(ny);
        let scratch_len = r2c
            .get_scratch_len()
            .max(c2r.get_scratch_len())
            .max(fwd.get_inplace_scratch_len())
            .max(inv.get_inplace_scratch_len());
        let nkx = nx / 2 + 1;
        let blocks = rayon::current_num_threads().max(1);
        Self {
            nx,
            ny,
            nkx,
            r2c,
            c2r,
            fwd,
            inv,
            rows: vec![0.0; nx * ny],
            rowspec: vec![Complex::new(0.0, 0.0); nkx * ny],
            scratch: (0..blocks)
                .map(|_| vec![Complex::new(0.0, 0.0); scratch_len])
                .collect(),
        }
    }

    fn spec_len(&self) -> usize {
        self.nkx * self.ny
    }

    /// Forward transform of `rows_in` input rows of width `w <= nx` (stride
    /// `w`), zero-padded to `nx * ny`, into `spec` (transposed layout).
    fn forward(&mut self, input: &[f64], w: usize, rows_in: usize, spec: &mut [Complex]) {
        let (nx, ny, nkx) = (self.nx, self.ny, self.nkx);
        assert!(w <= nx && rows_in <= ny && input.len() >= w * rows_in);
        assert_eq!(spec.len(), nkx * ny);
        let nb = self.scratch.len();
        let per = rows_in.div_ceil(nb).max(1);
        let r2c = &self.r2c;
        // x transforms of the non-zero rows.
        self.rows[..rows_in * nx]
            .par_chunks_mut(per * nx)
            .zip(self.rowspec[..rows_in * nkx].par_chunks_mut(per * nkx))
            .zip(self.scratch.par_iter_mut())
            .enumerate()
            .for_each(|(b, ((rr, rs), scr))| {
                for (k, (row, srow)) in rr.chunks_mut(nx).zip(rs.chunks_mut(nkx)).enumerate() {
                    let r = b * per + k;
                    row[..w].copy_from_slice(&input[r * w..r * w + w]);
                    row[w..].fill(0.0);
                    r2c.process_with_scratch(row, srow, scr)
                        .expect("r2c buffer sizes are fixed at plan time");
                }
            });
        // Transpose into columns (zero-padding rows >= rows_in), then y
        // transforms, blockwise in parallel.
        let per_c = nkx.div_ceil(nb).max(1);
        let rowspec = &self.rowspec;
        let fwd = &self.fwd;
        spec.par_chunks_mut(per_c * ny)
            .zip(self.scratch.par_iter_mut())
            .enumerate()
            .for_each(|(b, (cols, scr))| {
                let kx_begin = b * per_c;
                let ncols = cols.len() / ny;
                let mut g0 = 0;
                while g0 < ncols {
                    let gc = TRANSPOSE_GROUP.min(ncols - g0);
                    for r in 0..rows_in {
                        let src = &rowspec[r * nkx + kx_begin + g0..r * nkx + kx_begin + g0 + gc];
                        for (c, s) in src.iter().enumerate() {
                            cols[(g0 + c) * ny + r] = *s;
                        }
                    }
                    for c in 0..gc {
                        cols[(g0 + c) * ny + rows_in..(g0 + c + 1) * ny]
                            .fill(Complex::new(0.0, 0.0));
                    }
                    g0 += gc;
                }
                fwd.process_with_scratch(cols, scr);
            });
    }

    /// Inverse (unnormalised) transform of `spec` (destroyed); writes the
    /// first `rows_out` rows, first `w` columns, into `out` (stride `w`).
    fn inverse(&mut self, spec: &mut [Complex], out: &mut [f64], w: usize, rows_out: usize) {
        let (nx, ny, nkx) = (self.nx, self.ny, self.nkx);
        assert!(w <= nx && rows_out <= ny && out.len() >= w * rows_out);
        assert_eq!(spec.len(), nkx * ny);
        let nb = self.scratch.len();
        let per_c = nkx.div_ceil(nb).max(1);
        let inv = &self.inv;
        spec.par_chunks_mut(per_c * ny)
            .zip(self.scratch.par_iter_mut())
            .for_each(|(cols, scr)| inv.process_with_scratch(cols, scr));
        let per = rows_out.div_ceil(nb).max(1);
        let spec = &*spec;
        let c2r = &self.c2r;
        let even = nx % 2 == 0;
        self.rows[..rows_out * nx]
            .par_chunks_mut(per * nx)
            .zip(self.rowspec[..rows_out * nkx].par_chunks_mut(per * nkx))
            .zip(out[..rows_out * w].par_chunks_mut(per * w))
            .zip(self.scratch.par_iter_mut())
            .enumerate()
            .for_each(|(b, (((rr, rs), oo), scr))| {
                let r_begin = b * per;
                let nrows = rs.len() / nkx;
                // Transpose back, groups of rows at a time.
                let mut g0 = 0;
                while g0 < nrows {
                    let gr = TRANSPOSE_GROUP.min(nrows - g0);
                    for kx in 0..nkx {
                        let src = &spec[kx * ny + r_begin + g0..kx * ny + r_begin + g0 + gr];
                        for (r, s) in src.iter().enumerate() {
                            rs[(g0 + r) * nkx + kx] = *s;
                        }
                    }
                    g0 += gr;
                }
                for ((row, srow), orow) in rr
                    .chunks_mut(nx)
                    .zip(rs.chunks_mut(nkx))
                    .zip(oo.chunks_mut(w))
                {
                    // The spectrum of real data has real DC (and Nyquist)
                    // coefficients; drop round-off imaginary parts.
                    srow[0].im = 0.0;
                    if even {
                        srow[nkx - 1].im = 0.0;
                    }
                    c2r.process_with_scratch(srow, row, scr)
                        .expect("c2r buffer sizes are fixed at plan time");
                    orow.copy_from_slice(&row[..w]);
                }
            });
    }
}

/// Spectral Poisson solver on the periodic box `[0, nx h) x [0, ny h)`.
///
/// The mean of `omega` is not representable in a periodic stream function
/// (it would need `psi ~ r^2`); it is dropped (k = 0 mode set to zero), which
/// is the usual convention for periodic vortex methods where total
/// circulation is zero.
pub struct PeriodicPoisson2 {
    nx: usize,
    ny: usize,
    h: f64,
    fft: Rfft2,
    spec_a: Vec<Complex>,
    spec_b: Vec<Complex>,
    /// Wavenumbers along x (`0..=nx/2`) and y (signed), Nyquist-aware.
    kx: Vec<f64>,
    ky: Vec<f64>,
}

impl PeriodicPoisson2 {
    /// Plans the transforms for an `nx * ny` periodic grid of spacing `h`.
    pub fn new(nx: usize, ny: usize, h: f64) -> Self {
        let fft = Rfft2::new(nx, ny);
        let lx = nx as f64 * h;
        let ly = ny as f64 * h;
        let kx = (0..fft.nkx).map(|m| 2.0 * PI * m as f64 / lx).collect();
        let ky = (0..ny)
            .map(|m| {
                let s = if m <= ny / 2 {
                    m as f64
                } else {
                    m as f64 - ny as f64
                };
                2.0 * PI * s / ly
            })
            .collect();
        let n = fft.spec_len();
        Self {
            nx,
            ny,
            h,
            fft,
            spec_a: vec![Complex::new(0.0, 0.0); n],
            spec_b: vec![Complex::new(0.0, 0.0); n],
            kx,
            ky,
        }
    }

    /// Nodes along x.
    pub fn nx(&self) -> usize {
        self.nx
    }
    /// Nodes along y.
    pub fn ny(&self) -> usize {
        self.ny
    }
    /// Grid spacing.
    pub fn h(&self) -> f64 {
        self.h
    }

    /// Forward transform of omega and multiplication by `1/|k|^2 / (nx ny)`
    /// into `spec_a` (the normalised psi spectrum).
    fn psi_hat(&mut self, omega: &[f64]) {
        assert_eq!(omega.len(), self.nx * self.ny);
        let ny = self.ny;
        self.fft.forward(omega, self.nx, ny, &mut self.spec_a);
        let norm = 1.0 / (self.nx * self.ny) as f64;
        let (kx, ky) = (&self.kx, &self.ky);
        self.spec_a
            .par_chunks_mut(ny)
            .enumerate()
            .for_each(|(m, col)| {
                for (n, c) in col.iter_mut().enumerate() {
                    let k2 = kx[m] * kx[m] + ky[n] * ky[n];
                    *c = if k2 > 0.0 {
                        *c * (norm / k2)
                    } else {
                        Complex::new(0.0, 0.0)
                    };
                }
            });
    }

    /// `psi` with `lap(psi) = -(omega - mean(omega))`, zero mean.
    pub fn solve_psi(&mut self, omega: &[f64], psi: &mut [f64]) {
        self.psi_hat(omega);
        let (nx, ny) = (self.nx, self.ny);
        self.fft.inverse(&mut self.spec_a, psi, nx, ny);
    }

    /// Spectral velocity `u = dpsi/dy`, `v = -dpsi/dx`; Nyquist modes of the
    /// derivative are set to zero so the result is real. If `psi` is given
    /// it is filled too (one more inverse FFT).
    pub fn solve_velocity(
        &mut self,
        omega: &[f64],
        u: &mut [f64],
        v: &mut [f64],
        psi: Option<&mut [f64]>,
    ) {
        self.psi_hat(omega);
        let (nx, ny) = (self.nx, self.ny);
        let nyq_x = if nx % 2 == 0 { Some(nx / 2) } else { None };
        let nyq_y = if ny % 2 == 0 { Some(ny / 2) } else { None };
        let (kx, ky) = (&self.kx, &self.ky);
        // spec_b = -i kx psi_hat (v); spec_a becomes i ky psi_hat (u) after
        // psi is extracted.
        self.spec_b
            .par_chunks_mut(ny)
            .zip(self.spec_a.par_chunks(ny))
            .enumerate()
            .for_each(|(m, (b, a))| {
                let kxm = if Some(m) == nyq_x { 0.0 } else { kx[m] };
                for n in 0..ny {
                    // -i kx (re + i im) = kx im - i kx re
                    b[n] = Complex::new(kxm * a[n].im, -kxm * a[n].re);
                }
            });
        self.fft.inverse(&mut self.spec_b, v, nx, ny);
        if let Some(psi) = psi {
            // Keep the psi spectrum: transform a copy.
            self.spec_b.copy_from_slice(&self.spec_a);
            self.fft.inverse(&mut self.spec_b, psi, nx, ny);
        }
        self.spec_a.par_chunks_mut(ny).for_each(|a| {
            for n in 0..ny {
                let kyn = if Some(n) == nyq_y { 0.0 } else { ky[n] };
                // i ky (re + i im) = -ky im + i ky re
                a[n] = Complex::new(-kyn * a[n].im, kyn * a[n].re);
            }
        });
        self.fft.inverse(&mut self.spec_a, u, nx, ny);
    }
}

/// Cell average of `-ln(r)/(2 pi)` over the square `[-h/2, h/2]^2`:
/// `-(ln(h/2) + (ln 2 - 3 + pi/2)/2) / (2 pi)`, using
/// `int_0^1 int_0^1 ln(x^2 + y^2) dx dy = ln 2 - 3 + pi/2`.
pub fn green_cell_average(h: f64) -> f64 {
    -((0.5 * h).ln() + 0.5 * (2f64.ln() - 3.0 + 0.5 * PI)) / (2.0 * PI)
}

/// Free-space (unbounded) Poisson solver on an `nx * ny` grid of spacing `h`
/// by zero-padded (2x) cyclic convolution with `G(r) = -ln(r)/(2 pi)`
/// (Hockney & Eastwood). `psi(x_i) = h^2 sum_j G(x_i - x_j) omega_j`.
pub struct FreeSpacePoisson2 {
    nx: usize,
    ny: usize,
    h: f64,
    fft: Rfft2,
    /// `h^2 / (4 nx ny) * DFT(G)` on the padded grid (real because G is even),
    /// transposed layout.
    green_hat: Vec<f64>,
    spec: Vec<Complex>,
}

impl FreeSpacePoisson2 {
    /// Plans the padded transforms and transforms the Green's function.
    pub fn new(nx: usize, ny: usize, h: f64) -> Self {
        assert!(nx >= 2 && ny >= 2 && h > 0.0);
        let (mx, my) = (2 * nx, 2 * ny);
        let mut fft = Rfft2::new(mx, my);
        // Green's function on the padded grid with symmetric offsets.
        let mut g = vec![0.0; mx * my];
        g.par_chunks_mut(mx).enumerate().for_each(|(j, row)| {
            let dj = if j <= ny {
                j as f64
            } else {
                j as f64 - my as f64
            };
            for (i, v) in row.iter_mut().enumerate() {
                let di = if i <= nx {
                    i as f64
                } else {
                    i as f64 - mx as f64
                };
                *v = if i == 0 && j == 0 {
                    green_cell_average(h)
                } else {
                    -(h * (di * di + dj * dj).sqrt()).ln() / (2.0 * PI)
                };
            }
        });
        let mut spec = vec![Complex::new(0.0, 0.0); fft.spec_len()];
        fft.forward(&g, mx, my, &mut spec);
        let scale = h * h / (mx * my) as f64;
        let green_hat = spec.iter().map(|c| c.re * scale).collect();
        Self {
            nx,
            ny,
            h,
            fft,
            green_hat,
            spec,
        }
    }

    /// Nodes along x.
    pub fn nx(&self) -> usize {
        self.nx
    }
    /// Nodes along y.
    pub fn ny(&self) -> usize {
        self.ny
    }
    /// Grid spacing.
    pub fn h(&self) -> f64 {
        self.h
    }

    /// `psi = G * omega` on the grid (no boundary condition needed: `psi`
    /// behaves like `-Gamma ln(r)/(2 pi)` far away).
    pub fn solve_psi(&mut self, omega: &[f64], psi: &mut [f64]) {
        let (nx, ny) = (self.nx, self.ny);
        assert!(omega.len() == nx * ny && psi.len() == nx * ny);
        self.fft.forward(omega, nx, ny, &mut self.spec);
        let gh = &self.green_hat;
        self.spec
            .par_chunks_mut(4096)
            .zip(gh.par_chunks(4096))
            .for_each(|(s, g)| {
                for (a, b) in s.iter_mut().zip(g) {
                    *a *= *b;
                }
            });
        self.fft.inverse(&mut self.spec, psi, nx, ny);
    }

    /// `psi`, then `u = dpsi/dy`, `v = -dpsi/dx` by centred differences of
    /// the given order (second order next to the grid edge).
    pub fn solve_velocity(
        &mut self,
        omega: &[f64],
        psi: &mut [f64],
        u: &mut [f64],
        v: &mut [f64],
        order: FdOrder,
    ) {
        self.solve_psi(omega, psi);
        curl_of_stream_function(psi, self.nx, self.ny, self.h, Boundary::Free, order, u, v);
    }
}

/// Small cache of free-space solvers keyed by `(nx, ny, h)`: grids that follow
/// the vorticity are rounded to FFT-friendly sizes, so they reuse a handful
/// of plans for many steps. Least recently used entries are evicted.
pub struct FreeSpacePoissonCache {
    solvers: Vec<FreeSpacePoisson2>,
    capacity: usize,
}

impl FreeSpacePoissonCache {
    /// Cache holding at most `capacity` solvers.
    pub fn new(capacity: usize) -> Self {
        Self {
            solvers: Vec::new(),
            capacity: capacity.max(1),
        }
    }

    /// Solver for this grid, built (plans + Green's function transform) on
    /// first use.
    pub fn get(&mut self, nx: usize, ny: usize, h: f64) -> &mut FreeSpacePoisson2 {
        let pos = self
            .solvers
            .iter()
            .position(|s| s.nx == nx && s.ny == ny && s.h.to_bits() == h.to_bits());
        let solver = match pos {
            Some(p) => self.solvers.remove(p),
            None => {
                if self.solvers.len() >= self.capacity {
                    self.solvers.remove(0);
                }
                FreeSpacePoisson2::new(nx, ny, h)
            }
        };
        self.solvers.push(solver);
        self.solvers.last_mut().expect("just pushed")
    }

    /// Number of cached solvers.
    pub fn len(&self) -> usize {
        self.solvers.len()
    }

    /// True when no solver is cached.
    pub fn is_empty(&self) -> bool {
        self.solvers.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::biot_savart::{biot_savart_2d, Blobs};
    use crate::core::grid::GridSpec2;

    fn rel_l2(a: &[f64], b: &[f64]) -> f64 {
        let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
        let den: f64 = b.iter().map(|y| y * y).sum();
        (num / den).sqrt()
    }

    #[test]
    fn rfft2_matches_plain_dft() {
        let (nx, ny) = (6usize, 10usize);
        let mut r = crate::core::rng::SplitMix64::new(3);
        let rows_in = 7;
        let w = 5;
        let input: Vec<f64> = (0..w * rows_in).map(|_| r.uniform(-1.0, 1.0)).collect();
        let mut f = Rfft2::new(nx, ny);
        let mut spec = vec![Complex::new(0.0, 0.0); f.spec_len()];
        f.forward(&input, w, rows_in, &mut spec);
        for kx in 0..=nx / 2 {
            for ky in 0..ny {
                let mut s = Complex::new(0.0, 0.0);
                for y in 0..rows_in {
                    for x in 0..w {
                        let ph = -2.0
                            * PI
                            * (kx as f64 * x as f64 / nx as f64 + ky as f64 * y as f64 / ny as f64);
                        s += input[y * w + x] * Complex::new(ph.cos(), ph.sin());
                    }
                }
                let d = (s - spec[kx * ny + ky]).norm();
                assert!(d < 1e-12, "kx={kx} ky={ky}: {d}");
            }
        }
        // Round trip of the first rows.
        let mut back = vec![0.0; w * rows_in];
        f.inverse(&mut spec, &mut back, w, rows_in);
        for (a, b) in back.iter().zip(&input) {
            assert!((a / (nx * ny) as f64 - b).abs() < 1e-13);
        }
    }

    #[test]
    fn green_cell_average_matches_quadrature() {
        let h = 0.37;
        let m = 400;
        let mut s = 0.0;
        for j in 0..m {
            for i in 0..m {
                let x = (i as f64 + 0.5) / m as f64 * h - 0.5 * h;
                let y = (j as f64 + 0.5) / m as f64 * h - 0.5 * h;
                s += -(x * x + y * y).sqrt().ln() / (2.0 * PI);
            }
        }
        s /= (m * m) as f64;
        assert!(
            (s - green_cell_average(h)).abs() < 1e-5,
            "{s} vs {}",
            green_cell_average(h)
        );
    }

    #[test]
    fn periodic_solver_is_exact_for_trig_modes() {
        let n = 32;
        let h = 2.0 * PI / n as f64;
        // Non-square grid with same spacing: lx = 32 h = 2 pi, ly = 24 h.
        let mut p = PeriodicPoisson2::new(n, 24, h);
        let (nx, ny) = (n, 24);
        let ly = ny as f64 * h;
        let ky1 = 2.0 * PI / ly;
        let mut om = vec![0.0; nx * ny];
        let mut psi_ex = vec![0.0; nx * ny];
        let mut u_ex = vec![0.0; nx * ny];
        let mut v_ex = vec![0.0; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = (i as f64 * h, j as f64 * h);
                // psi = sin(2x) cos(3 ky1 y) + 0.5 cos(x)
                let k = 3.0 * ky1;
                let psi = (2.0 * x).sin() * (k * y).cos() + 0.5 * x.cos();
                psi_ex[i + nx * j] = psi;
                om[i + nx * j] = (4.0 + k * k) * (2.0 * x).sin() * (k * y).cos() + 0.5 * x.cos();
                u_ex[i + nx * j] = -k * (2.0 * x).sin() * (k * y).sin();
                v_ex[i + nx * j] = -(2.0 * (2.0 * x).cos() * (k * y).cos() - 0.5 * x.sin());
            }
        }
        let mut psi = vec![0.0; nx * ny];
        p.solve_psi(&om, &mut psi);
        let e = psi
            .iter()
            .zip(&psi_ex)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(e < 1e-12, "psi error {e}");
        let mut u = vec![0.0; nx * ny];
        let mut v = vec![0.0; nx * ny];
        let mut psi2 = vec![0.0; nx * ny];
        p.solve_velocity(&om, &mut u, &mut v, Some(&mut psi2));
        let eu = u
            .iter()
            .zip(&u_ex)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let ev = v
            .iter()
            .zip(&v_ex)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let ep = psi2
            .iter()
            .zip(&psi_ex)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            eu < 1e-12 && ev < 1e-12 && ep < 1e-12,
            "u {eu} v {ev} psi {ep}"
        );
    }

    /// Smooth non-band-limited periodic field: spectral psi converges faster
    /// than any power; 4th-order differencing of it converges at order 4.
    #[test]
    fn periodic_convergence_orders() {
        // psi = exp(sin x) cos(y): lap psi = (cos^2 x - sin x - 1) exp(sin x) cos y.
        let psi_f = |x: f64, y: f64| x.sin().exp() * y.cos();
        let om_f = |x: f64, y: f64| -((x.cos().powi(2) - x.sin() - 1.0) * x.sin().exp() * y.cos());
        let u_f = |x: f64, y: f64| -x.sin().exp() * y.sin();
        let mut e_spec = Vec::new();
        let mut e_fd = Vec::new();
        for n in [16usize, 32] {
            let h = 2.0 * PI / n as f64;
            let g = GridSpec2::new(0.0, 0.0, h, n, n);
            let om: Vec<f64> = (0..n * n)
                .map(|k| {
                    let (x, y) = g.node(k % n, k / n);
                    om_f(x, y)
                })
                .collect();
            let ex: Vec<f64> = (0..n * n)
                .map(|k| {
                    let (x, y) = g.node(k % n, k / n);
                    psi_f(x, y)
                })
                .collect();
            let uex: Vec<f64> = (0..n * n)
                .map(|k| {
                    let (x, y) = g.node(k % n, k / n);
                    u_f(x, y)
                })
                .collect();
            let mut p = PeriodicPoisson2::new(n, n, h);
            let mut psi = vec![0.0; n * n];
            p.solve_psi(&om, &mut psi);
            // psi_ex has mean I0(1)*0 over y -> zero mean already (cos y).
            e_spec.push(rel_l2(&psi, &ex));
            let mut u = vec![0.0; n * n];
            let mut v = vec![0.0; n * n];
            curl_of_stream_function(
                &psi,
                n,
                n,
                h,
                Boundary::Periodic,
                FdOrder::Fourth,
                &mut u,
                &mut v,
            );
            e_fd.push(rel_l2(&u, &uex));
        }
        let p_spec = (e_spec[0] / e_spec[1]).log2();
        let p_fd = (e_fd[0] / e_fd[1]).log2();
        eprintln!("periodic: spectral psi rel L2 {e_spec:?} (order {p_spec:.1}); 4th-order FD u {e_fd:?} (order {p_fd:.2})");
        assert!(
            e_spec[1] < 1e-12 && p_spec > 6.0,
            "spectral psi errors {e_spec:?} order {p_spec:.2}"
        );
        assert!(
            p_fd > 3.8,
            "4th-order velocity order {p_fd:.2}, errors {e_fd:?}"
        );
    }

    /// Compactly supported smooth vorticity omega = (1 - r^2)^6 with a closed
    /// form stream function; the free-space solver converges at order 2.
    #[test]
    fn free_space_converges_second_order_to_analytic_psi() {
        const M: i32 = 7; // omega = (1 - r^2)^(M - 1)
        let omega = |r2: f64| {
            if r2 < 1.0 {
                (1.0 - r2).powi(M - 1)
            } else {
                0.0
            }
        };
        // Gamma(r) = pi (1 - (1 - r^2)^M) / M ; u_theta = Gamma/(2 pi r) ;
        // psi(r) = -int u_theta dr, psi(r >= 1) = -(pi/M)/(2 pi) ln r.
        let psi_exact = |r2: f64| {
            let gt = PI / M as f64;
            if r2 >= 1.0 {
                -gt / (2.0 * PI) * 0.5 * r2.ln()
            } else {
                // psi(r) = psi(1) + int_r^1 u_theta ds, with
                // int (1 - (1-s^2)^M)/(2 M s) ds = (1/2M) sum_j C(M,j)(-1)^(j+1) s^(2j)/(2j).
                let prim = |s2: f64| {
                    let mut acc = 0.0;
                    let mut c = 1.0;
                    for j in 1..=M {
                        c = c * (M - j + 1) as f64 / j as f64;
                        let sign = if j % 2 == 1 { 1.0 } else { -1.0 };
                        acc += c * sign * s2.powi(j) / (2.0 * j as f64);
                    }
                    acc / (2.0 * M as f64)
                };
                prim(1.0) - prim(r2)
            }
        };
        let mut errs = Vec::new();
        let mut e_u = Vec::new();
        for n in [32usize, 64, 128] {
            let h = 2.4 / n as f64;
            let g = GridSpec2::new(-1.2, -1.2, h, n + 1, n + 1);
            let (nx, ny) = (g.nx, g.ny);
            let mut om = vec![0.0; nx * ny];
            let mut ex = vec![0.0; nx * ny];
            let mut uex = vec![0.0; nx * ny];
            for j in 0..ny {
                for i in 0..nx {
                    let (x, y) = g.node(i, j);
                    let r2 = x * x + y * y;
                    om[i + nx * j] = omega(r2);
                    ex[i + nx * j] = psi_exact(r2);
                    let gam = PI * (1.0 - (1.0 - r2.min(1.0)).powi(M)) / M as f64;
                    uex[i + nx * j] = if r2 > 0.0 {
                        -gam / (2.0 * PI * r2) * y
                    } else {
                        0.0
                    };
                }
            }
            let mut s = FreeSpacePoisson2::new(nx, ny, h);
            let mut psi = vec![0.0; nx * ny];
            let mut u = vec![0.0; nx * ny];
            let mut v = vec![0.0; nx * ny];
            s.solve_velocity(&om, &mut psi, &mut u, &mut v, FdOrder::Fourth);
            errs.push(rel_l2(&psi, &ex));
            e_u.push(rel_l2(&u, &uex));
        }
        let p1 = (errs[0] / errs[1]).log2();
        let p2 = (errs[1] / errs[2]).log2();
        let q = (e_u[1] / e_u[2]).log2();
        eprintln!(
            "free-space: psi rel L2 {errs:?} orders {p1:.2} {p2:.2}; u rel L2 {e_u:?} order {q:.2}"
        );
        assert!(
            p1 > 1.8 && p2 > 1.8,
            "free-space psi orders {p1:.2} {p2:.2}, errors {errs:?}"
        );
        assert!(q > 1.8, "free-space velocity order {q:.2}, errors {e_u:?}");
    }

    /// The grid vorticity of Gaussian blobs induces, exactly, the regularised
    /// Biot-Savart velocity of those blobs: the free-space solver plus
    /// differencing must converge to the direct sum.
    #[test]
    fn free_space_agrees_with_direct_biot_savart_on_blobs() {
        let sigma = 0.25;
        let bx = [0.1, -0.4, 0.5];
        let by = [0.0, 0.3, -0.35];
        let bg = [1.0, -0.6, 0.8];
        let mut errs = Vec::new();
        for n in [32usize, 64, 128] {
            let h = 4.0 / n as f64;
            let g = GridSpec2::new(-2.0, -2.0, h, n + 1, n + 1);
            let (nx, ny) = (g.nx, g.ny);
            let mut om = vec![0.0; nx * ny];
            let mut tx = Vec::new();
            let mut ty = Vec::new();
            for j in 0..ny {
                for i in 0..nx {
                    let (x, y) = g.node(i, j);
                    let mut w = 0.0;
                    for q in 0..3 {
                        let r2 = (x - bx[q]).powi(2) + (y - by[q]).powi(2);
                        w += bg[q] / (2.0 * PI * sigma * sigma)
                            * (-r2 / (2.0 * sigma * sigma)).exp();
                    }
                    om[i + nx * j] = w;
                    tx.push(x);
                    ty.push(y);
                }
            }
            let mut s = FreeSpacePoisson2::new(nx, ny, h);
            let mut psi = vec![0.0; nx * ny];
            let mut u = vec![0.0; nx * ny];
            let mut v = vec![0.0; nx * ny];
            s.solve_velocity(&om, &mut psi, &mut u, &mut v, FdOrder::Fourth);
            let mut ud = vec![0.0; nx * ny];
            let mut vd = vec![0.0; nx * ny];
            let src = Blobs {
                x: &bx,
                y: &by,
                gamma: &bg,
                sigma,
            };
            biot_savart_2d(&src, &tx, &ty, &mut ud, &mut vd);
            // Compare inside |x|,|y| <= 1.5 (away from the 2nd-order edges).
            let mut num = 0.0;
            let mut den = 0.0;
            for k in 0..nx * ny {
                if tx[k].abs() <= 1.5 && ty[k].abs() <= 1.5 {
                    num += (u[k] - ud[k]).powi(2) + (v[k] - vd[k]).powi(2);
                    den += ud[k].powi(2) + vd[k].powi(2);
                }
            }
            errs.push((num / den).sqrt());
        }
        let p = (errs[1] / errs[2]).log2();
        eprintln!(
            "free-space FD velocity vs direct Biot-Savart on blobs: rel L2 {errs:?}, order {p:.2}"
        );
        assert!(
            errs[2] < 1e-3 && p > 1.8,
            "VIC vs direct on blobs: errors {errs:?}, order {p:.2}"
        );
    }

    #[test]
    fn cache_reuses_solvers() {
        let mut c = FreeSpacePoissonCache::new(2);
        c.get(8, 8, 0.1);
        c.get(8, 8, 0.1);
        assert_eq!(c.len(), 1);
        c.get(16, 8, 0.1);
        c.get(8, 16, 0.1);
        assert_eq!(c.len(), 2);
        assert_eq!(c.get(8, 16, 0.1).nx(), 8);
    }
}
