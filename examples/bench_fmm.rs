//! Timing of the fast vortex-blob sums against the direct sum.
//!
//! `cargo run --release --example bench_fmm -- [--n N[,N..]] [--dump DIR] [--reps R] [--dist uniform|clusters]`
//!
//! For each N: seeded particles (uniform in the unit square, circulations in
//! [-1, 1], sigma = 1/sqrt(N)), time per velocity evaluation (best of R) of
//! direct (N <= 2e4), treecode at 1e-3/1e-6 and FMM at 1e-3/1e-6/1e-9, with the
//! achieved errors (relative L2 and max-norm relative to max |u|) against the
//! direct sum on 1000 random targets. `--dump DIR` writes the points as raw
//! little-endian f64 (`x`, `y`, `gamma` concatenated) to `DIR/points_N.bin`
//! and the direct reference at the check targets (`index, u, v` triples) to
//! `DIR/ref_N.bin`, for `benches/fmm2d_compare.py`. `--sigma-scale S` sets
//! `sigma = S / sqrt(N)` (S = 1e-6 makes the blob sum the singular sum to
//! round-off on random points). One JSON object per line on stdout.
//!
//! `--dist lattice` instead samples a smooth flow the way a remeshed vortex
//! method holds it: a Gaussian vortex (core 0.08 at the centre of the unit
//! square) on the lattice of spacing `h = 1/sqrt(N)`, `Gamma = omega h^2`,
//! blob core `sigma = h` (the `vortex2d` default). Every method, `vic`
//! included (P2M, free-space FFT Poisson, 4th-order curl, M2P on the lattice
//! grid), is then measured against the exact velocity of the continuous
//! vortex, so that the table shows time at equal accuracy: where the fast
//! sums beat the direct one and where VIC beats the fast sums.

use partiflow::core::biot_savart::{biot_savart_2d, Blobs};
use partiflow::core::finite_difference::{curl_of_stream_function, FdOrder};
use partiflow::core::fmm2d::{Diagnostics, Fmm2d, FmmParams};
use partiflow::core::grid::GridSpec2;
use partiflow::core::interpolation::{m2p_2d, Boundary, P2m};
use partiflow::core::poisson::FreeSpacePoisson2;
use partiflow::core::rng::SplitMix64;
use partiflow::core::treecode2d::Treecode2d;
use std::io::Write;
use std::time::Instant;

fn points(n: usize, clusters: bool, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut r = SplitMix64::new(seed);
    let cs = [
        (0.2, 0.3, 0.05),
        (0.7, 0.6, 0.02),
        (0.4, 0.8, 0.01),
        (0.85, 0.15, 0.1),
    ];
    let mut x = Vec::with_capacity(n);
    let mut y = Vec::with_capacity(n);
    let mut g = Vec::with_capacity(n);
    for i in 0..n {
        if clusters {
            let (cx, cy, w) = cs[i % cs.len()];
            x.push(cx + w * r.normal());
            y.push(cy + w * r.normal());
        } else {
            x.push(r.next_f64());
            y.push(r.next_f64());
        }
        g.push(r.uniform(-1.0, 1.0));
    }
    (x, y, g)
}

/// Core radius of the Gaussian vortex of `--dist lattice`.
const CORE: f64 = 0.08;

/// Lattice particles of the Gaussian vortex of unit circulation
/// `omega = exp(-r^2 / (2 CORE^2)) / (2 pi CORE^2)` at (0.5, 0.5), spacing
/// `1/side`; returns the points and `h`.
fn lattice(n: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, f64) {
    let side = (n as f64).sqrt().round().max(2.0) as usize;
    let h = 1.0 / side as f64;
    let (mut x, mut y, mut g) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..side {
        for i in 0..side {
            let (px, py) = ((i as f64 + 0.5) * h, (j as f64 + 0.5) * h);
            let r2 = (px - 0.5).powi(2) + (py - 0.5).powi(2);
            let omega =
                (-r2 / (2.0 * CORE * CORE)).exp() / (2.0 * std::f64::consts::PI * CORE * CORE);
            x.push(px);
            y.push(py);
            g.push(omega * h * h);
        }
    }
    (x, y, g, h)
}

/// Exact velocity of the lattice case's vortex at `(x, y)`.
fn gaussian_vortex_velocity(x: f64, y: f64) -> (f64, f64) {
    let (dx, dy) = (x - 0.5, y - 0.5);
    let r2 = dx * dx + dy * dy;
    if r2 < 1e-300 {
        return (0.0, 0.0);
    }
    let f = (1.0 - (-r2 / (2.0 * CORE * CORE)).exp()) / (2.0 * std::f64::consts::PI * r2);
    (-dy * f, dx * f)
}

/// VIC velocity at the particles (the solver's velocity evaluation): P2M on
/// the covering grid, free-space FFT Poisson, 4th-order curl, M2P. The plans
/// and buffers are kept across calls, as in the solver.
struct Vic {
    grid: GridSpec2,
    p2m: P2m,
    poisson: FreeSpacePoisson2,
    omega: Vec<f64>,
    psi: Vec<f64>,
    ug: Vec<f64>,
    vg: Vec<f64>,
}

impl Vic {
    fn new(x: &[f64], y: &[f64], h: f64) -> Self {
        let grid = GridSpec2::covering(x, y, h, 2).expect("finite points");
        let n = grid.len();
        Self {
            grid,
            p2m: P2m::new(),
            poisson: FreeSpacePoisson2::new(grid.nx, grid.ny, h),
            omega: vec![0.0; n],
            psi: vec![0.0; n],
            ug: vec![0.0; n],
            vg: vec![0.0; n],
        }
    }

    fn velocity(&mut self, x: &[f64], y: &[f64], g: &[f64], u: &mut [f64], v: &mut [f64]) {
        let gr = self.grid;
        let inv_vol = 1.0 / (gr.h * gr.h);
        self.p2m
            .p2m_2d_scaled(&gr, Boundary::Free, x, y, g, inv_vol, &mut self.omega);
        self.poisson.solve_psi(&self.omega, &mut self.psi);
        curl_of_stream_function(
            &self.psi,
            gr.nx,
            gr.ny,
            gr.h,
            Boundary::Free,
            FdOrder::Fourth,
            &mut self.ug,
            &mut self.vg,
        );
        m2p_2d(&gr, Boundary::Free, [&self.ug, &self.vg], x, y, [u, v]);
    }
}

fn errors(u: &[f64], v: &[f64], idx: &[usize], ud: &[f64], vd: &[f64]) -> (f64, f64) {
    let (mut num, mut den, mut emax, mut umax) = (0.0, 0.0, 0.0f64, 0.0f64);
    for (k, &i) in idx.iter().enumerate() {
        let e2 = (u[i] - ud[k]).powi(2) + (v[i] - vd[k]).powi(2);
        let m2 = ud[k] * ud[k] + vd[k] * vd[k];
        num += e2;
        den += m2;
        emax = emax.max(e2.sqrt());
        umax = umax.max(m2.sqrt());
    }
    ((num / den).sqrt(), emax / umax)
}

fn time<F: FnMut() -> Diagnostics>(reps: usize, mut f: F) -> (f64, Diagnostics) {
    let mut best = f64::INFINITY;
    let mut d = Diagnostics::default();
    for _ in 0..reps {
        let t = Instant::now();
        d = f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    (best, d)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut ns = vec![1_000usize, 10_000, 100_000, 1_000_000];
    let mut dump: Option<String> = None;
    let mut reps = 3usize;
    let mut clusters = false;
    let mut on_lattice = false;
    let mut leaf = 0usize;
    let mut theta = 0.0f64;
    let mut sigma_scale = 1.0f64;
    let mut tols = vec![1e-3, 1e-6, 1e-9];
    let mut methods = String::from("direct,fmm,treecode,vic");
    let mut i = 1;
    while i < args.len() {
        match args[i].as_str() {
            "--n" => {
                ns = args[i + 1]
                    .split(',')
                    .map(|s| s.parse::<f64>().expect("N") as usize)
                    .collect()
            }
            "--dump" => dump = Some(args[i + 1].clone()),
            "--reps" => reps = args[i + 1].parse().expect("reps"),
            "--dist" => {
                clusters = args[i + 1] == "clusters";
                on_lattice = args[i + 1] == "lattice";
            }
            "--leaf" => leaf = args[i + 1].parse().expect("leaf"),
            "--sigma-scale" => sigma_scale = args[i + 1].parse().expect("sigma scale"),
            "--theta" => theta = args[i + 1].parse().expect("theta"),
            "--tols" => {
                tols = args[i + 1]
                    .split(',')
                    .map(|s| s.parse().expect("tol"))
                    .collect()
            }
            "--methods" => methods = args[i + 1].clone(),
            _ => panic!("unknown argument {}", args[i]),
        }
        i += 2;
    }
    let threads = rayon::current_num_threads();
    for &n in &ns {
        let (x, y, g, sigma) = if on_lattice {
            let (x, y, g, h) = lattice(n);
            (x, y, g, h)
        } else {
            let (x, y, g) = points(n, clusters, 42 + n as u64);
            (x, y, g, sigma_scale / (n as f64).sqrt())
        };
        let n = x.len();
        if let Some(dir) = &dump {
            let mut f = std::fs::File::create(format!("{dir}/points_{n}.bin")).expect("dump file");
            for a in x.iter().chain(&y).chain(&g) {
                f.write_all(&a.to_le_bytes()).expect("write");
            }
        }
        let mut r = SplitMix64::new(7);
        let m = if methods.contains("noref") {
            1
        } else {
            n.min(1000)
        };
        let idx: Vec<usize> = if m == n {
            (0..n).collect()
        } else {
            (0..m).map(|_| (r.next_u64() % n as u64) as usize).collect()
        };
        let tx: Vec<f64> = idx.iter().map(|&i| x[i]).collect();
        let ty: Vec<f64> = idx.iter().map(|&i| y[i]).collect();
        let (mut ud, mut vd) = (vec![0.0; m], vec![0.0; m]);
        let src = Blobs {
            x: &x,
            y: &y,
            gamma: &g,
            sigma,
        };
        if on_lattice {
            for k in 0..m {
                (ud[k], vd[k]) = gaussian_vortex_velocity(tx[k], ty[k]);
            }
        } else {
            biot_savart_2d(&src, &tx, &ty, &mut ud, &mut vd);
        }
        if let Some(dir) = &dump {
            let mut f = std::fs::File::create(format!("{dir}/ref_{n}.bin")).expect("dump file");
            for (k, &i) in idx.iter().enumerate() {
                for a in [i as f64, ud[k], vd[k]] {
                    f.write_all(&a.to_le_bytes()).expect("write");
                }
            }
        }
        let (mut u, mut v) = (vec![0.0; n], vec![0.0; n]);
        let emit = |method: &str, tol: f64, t: f64, d: Option<Diagnostics>, err: (f64, f64)| {
            let d = d.unwrap_or_default();
            println!(
                "{{\"n\": {n}, \"method\": \"{method}\", \"tol\": {tol:e}, \"time_s\": {t:.6e}, \"l2\": {:.3e}, \"linf\": {:.3e}, \"order\": {}, \"theta\": {}, \"depth\": {}, \"leaves\": {}, \"far\": {}, \"near\": {}, \"threads\": {threads}}}",
                err.0, err.1, d.order, d.theta, d.depth, d.leaves, d.far_interactions, d.near_pairs
            );
        };
        if n <= 20_000 && methods.contains("direct") {
            let (t, _) = time(reps, || {
                biot_savart_2d(&src, &x, &y, &mut u, &mut v);
                Diagnostics::default()
            });
            let err = if on_lattice {
                errors(&u, &v, &idx, &ud, &vd)
            } else {
                (0.0, 0.0)
            };
            emit("direct", 0.0, t, None, err);
        }
        if on_lattice && methods.contains("vic") {
            let mut vic = Vic::new(&x, &y, sigma);
            let (t, _) = time(reps, || {
                vic.velocity(&x, &y, &g, &mut u, &mut v);
                Diagnostics::default()
            });
            emit("vic", 0.0, t, None, errors(&u, &v, &idx, &ud, &vd));
        }
        for &tol in tols.iter().filter(|_| methods.contains("fmm")) {
            let mut fmm = Fmm2d::new(FmmParams {
                tolerance: tol,
                leaf_size: if leaf > 0 { leaf } else { 40 },
                sigma,
            });
            if theta > 0.0 {
                fmm.set_theta(theta);
            }
            let (t, d) = time(reps, || {
                fmm.evaluate(&x, &y, &g, &mut u, &mut v).expect("valid")
            });
            emit("fmm", tol, t, Some(d), errors(&u, &v, &idx, &ud, &vd));
        }
        for &tol in tols
            .iter()
            .filter(|&&t| methods.contains("treecode") && t >= 1e-6)
        {
            let mut tc = Treecode2d::new(FmmParams {
                tolerance: tol,
                leaf_size: if leaf > 0 { leaf } else { 32 },
                sigma,
            });
            let (t, d) = time(reps.min(2), || {
                tc.evaluate(&x, &y, &g, &mut u, &mut v).expect("valid")
            });
            emit("treecode", tol, t, Some(d), errors(&u, &v, &idx, &ud, &vd));
        }
    }
}
