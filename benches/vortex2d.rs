//! Criterion benchmarks of the 2D vortex method's operators, sized for a
//! 2-core machine (`cargo bench --bench vortex2d`): the particle-mesh
//! transfers, the free-space FFT Poisson solve and the remeshing on a 512^2
//! lattice, one whole RK3 step of the VIC solver, the direct Biot-Savart sum
//! (throughput in pair interactions) and the FMM at tolerance 1e-6. The
//! 1e6-particle figures of the issue notes come from
//! `examples/bench_vic.rs` and `examples/bench_fmm.rs`.
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use partiflow::core::biot_savart::{biot_savart_2d, Blobs};
use partiflow::core::finite_difference::{curl_of_stream_function, FdOrder};
use partiflow::core::fmm2d::{Fmm2d, FmmParams};
use partiflow::core::grid::GridSpec2;
use partiflow::core::interpolation::{m2p_2d, Boundary, P2m};
use partiflow::core::poisson::FreeSpacePoisson2;
use partiflow::core::remesh::{ParticleBuffers2, Remesher2};
use partiflow::core::rng::SplitMix64;
use partiflow::solvers::vortex::vic::{VortexConfig, VortexSolver2};
use std::hint::black_box;

/// Lattice particles of a Gaussian vortex on `[0, 1]^2` with spacing
/// `1/side`, displaced by up to 0.3 cells (as after an RK stage).
fn particles(side: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, f64) {
    let h = 1.0 / side as f64;
    let mut r = SplitMix64::new(11);
    let (mut x, mut y, mut g) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..side {
        for i in 0..side {
            let (px, py) = (i as f64 * h, j as f64 * h);
            let w = (-((px - 0.5).powi(2) + (py - 0.5).powi(2)) / 0.02).exp();
            x.push(px + 0.3 * h * r.uniform(-1.0, 1.0));
            y.push(py + 0.3 * h * r.uniform(-1.0, 1.0));
            g.push(w * h * h);
        }
    }
    (x, y, g, h)
}

fn particle_mesh(c: &mut Criterion) {
    let (x, y, g, h) = particles(512);
    let grid = GridSpec2::covering(&x, &y, h, 2).expect("finite particles");
    let n = grid.len();
    let (mut omega, mut psi, mut ug, mut vg) =
        (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let (mut u, mut v) = (vec![0.0; x.len()], vec![0.0; x.len()]);
    let mut p2m = P2m::new();
    let mut poisson = FreeSpacePoisson2::new(grid.nx, grid.ny, h);
    let mut remesher = Remesher2::new();
    let mut out = ParticleBuffers2::default();
    let mut group = c.benchmark_group("particle_mesh_512");
    group.sample_size(20);
    group.throughput(Throughput::Elements(x.len() as u64));
    group.bench_function("p2m", |b| {
        b.iter(|| p2m.p2m_2d(&grid, Boundary::Free, &x, &y, &g, &mut omega))
    });
    group.bench_function("fft_poisson_free_space", |b| {
        b.iter(|| poisson.solve_psi(&omega, &mut psi))
    });
    group.bench_function("curl_4th_order", |b| {
        b.iter(|| {
            curl_of_stream_function(
                &psi,
                grid.nx,
                grid.ny,
                h,
                Boundary::Free,
                FdOrder::Fourth,
                &mut ug,
                &mut vg,
            )
        })
    });
    group.bench_function("m2p_uv", |b| {
        b.iter(|| m2p_2d(&grid, Boundary::Free, [&ug, &vg], &x, &y, [&mut u, &mut v]))
    });
    group.bench_function("remesh", |b| {
        b.iter(|| remesher.remesh(&grid, Boundary::Free, &x, &y, &g, 1e-8, &mut out))
    });
    group.finish();
}

fn vic_step(c: &mut Criterion) {
    let h = 1.0 / 512.0;
    let cfg = VortexConfig::free_space(h, 0.0);
    // Core such that the 1e-8 cut-off radius (250 cells) stays inside the
    // unit square: the support, grid and FFT plans stay fixed.
    let s = 250.0 * h / (2.0f64 * 18.42).sqrt();
    let mut solver = VortexSolver2::from_vorticity(cfg, [0.0, 1.0, 0.0, 1.0], |x, y| {
        (-((x - 0.5).powi(2) + (y - 0.5).powi(2)) / (2.0 * s * s)).exp()
    })
    .expect("valid configuration");
    let mut group = c.benchmark_group("vic_rk3_step_512");
    group.sample_size(10);
    group.throughput(Throughput::Elements(solver.len() as u64));
    // The axisymmetric vortex is steady: successive steps cost the same.
    group.bench_function("step", |b| {
        b.iter(|| black_box(solver.advance().expect("stable step")))
    });
    group.finish();
}

fn fast_summation(c: &mut Criterion) {
    let mut group = c.benchmark_group("biot_savart");
    group.sample_size(10);
    for n in [2_000usize, 8_000] {
        let mut r = SplitMix64::new(n as u64);
        let x: Vec<f64> = (0..n).map(|_| r.next_f64()).collect();
        let y: Vec<f64> = (0..n).map(|_| r.next_f64()).collect();
        let g: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let sigma = 1.0 / (n as f64).sqrt();
        let src = Blobs {
            x: &x,
            y: &y,
            gamma: &g,
            sigma,
        };
        let (mut u, mut v) = (vec![0.0; n], vec![0.0; n]);
        group.throughput(Throughput::Elements((n * n) as u64));
        group.bench_with_input(BenchmarkId::new("direct_pairs", n), &n, |b, _| {
            b.iter(|| biot_savart_2d(&src, &x, &y, &mut u, &mut v))
        });
        group.throughput(Throughput::Elements(n as u64));
        let mut fmm = Fmm2d::new(FmmParams {
            tolerance: 1e-6,
            leaf_size: 40,
            sigma,
        });
        group.bench_with_input(BenchmarkId::new("fmm_1e-6", n), &n, |b, _| {
            b.iter(|| fmm.evaluate(&x, &y, &g, &mut u, &mut v).expect("finite"))
        });
    }
    group.finish();
}

criterion_group!(benches, particle_mesh, vic_step, fast_summation);
criterion_main!(benches);
