//! Timing of one RK3 step of the free-space VIC solver at ~1e6 particles on a
//! 1024^2 grid (padded FFTs 2048^2), broken into its parts, and of the direct
//! Biot-Savart sum at N = 1e4. Run with `cargo run --release --example bench_vic`.
//!
//! Last measured (2 shared cores, AVX-512; CPU time per thread, minimum of
//! 4 runs): P2M 6.3 ms, M2P 6.8 ms, FFT Poisson 22 ms, remesh 10 ms per
//! call; solver step 119 ms = 1.8 x its FFTs (2.25 x before the blocked
//! P2M/M2P kernels and the nodal first stage). Wall-clock times on a loaded
//! machine vary by 2x between runs, so the solver step is timed in pairs
//! with its three FFT solves and the median ratio is reported (three runs:
//! 1.87-2.01 x wall, 1.88-1.91 x CPU).
use partiflow::core::biot_savart::{biot_savart_2d, biot_savart_2d_with_gradient, Blobs};
use partiflow::core::finite_difference::{curl_of_stream_function, max_velocity_gradient, FdOrder};
use partiflow::core::grid::{copy_lattice_window, GridSpec2};
use partiflow::core::interpolation::{m2p_2d, m2p_2d_at_nodes, Boundary, P2m};
use partiflow::core::poisson::FreeSpacePoisson2;
use partiflow::core::remesh::{ParticleBuffers2, Remesher2};
use partiflow::core::rng::SplitMix64;
use partiflow::solvers::vortex::vic::{VortexConfig, VortexSolver2};
use std::time::Instant;

/// Process CPU time (all threads), in seconds: the sum of the threads'
/// scheduler run times (nanoseconds, /proc/self/task/*/schedstat), or where
/// those are missing user + system time from /proc/self/stat (clock ticks
/// of 1/100 s, too coarse for single calls of a few ms). On a shared
/// machine the wall-clock time of a 2-thread run is inflated by other
/// processes; CPU time / threads is what the run would take on 2 idle cores.
fn cpu_time() -> f64 {
    let run_ns = std::fs::read_dir("/proc/self/task").ok().and_then(|tasks| {
        let mut sum = 0u64;
        for t in tasks.flatten() {
            let s = std::fs::read_to_string(t.path().join("schedstat")).ok()?;
            sum += s.split_whitespace().next()?.parse::<u64>().ok()?;
        }
        Some(sum)
    });
    if let Some(ns) = run_ns {
        return ns as f64 * 1e-9;
    }
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let tick = |k: usize| f.get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

/// (best wall-clock seconds, mean CPU seconds per call / threads).
fn best_of<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, f64) {
    let mut best = f64::INFINITY;
    let c0 = cpu_time();
    for _ in 0..reps {
        let t = Instant::now();
        std::hint::black_box(f());
        best = best.min(t.elapsed().as_secs_f64());
    }
    let threads = rayon::current_num_threads() as f64;
    (best, (cpu_time() - c0) / reps as f64 / threads)
}

fn main() {
    println!("rayon threads: {}", rayon::current_num_threads());
    let n_side = 1000usize;
    let h = 1.0 / n_side as f64;
    let cfg = VortexConfig::free_space(h, 0.0);
    let sd = 0.3;
    let t = Instant::now();
    let solver = VortexSolver2::from_vorticity(cfg, [0.0, 1.0, 0.0, 1.0], |x, y| {
        (-((x - 0.5).powi(2) + (y - 0.5).powi(2)) / (2.0 * sd * sd)).exp()
    })
    .unwrap();
    println!(
        "setup: {} particles in {:.3} s",
        solver.len(),
        t.elapsed().as_secs_f64()
    );
    let (x, y, g) = (
        solver.x().to_vec(),
        solver.y().to_vec(),
        solver.gamma().to_vec(),
    );
    let grid = GridSpec2::covering(&x, &y, h, cfg.margin).unwrap();
    println!(
        "grid {} x {} (padded FFT {} x {})",
        grid.nx,
        grid.ny,
        2 * grid.nx,
        2 * grid.ny
    );

    // Components of one velocity evaluation.
    let n = grid.len();
    let mut omega = vec![0.0; n];
    let mut psi = vec![0.0; n];
    let mut ug = vec![0.0; n];
    let mut vg = vec![0.0; n];
    let mut u = vec![0.0; x.len()];
    let mut v = vec![0.0; x.len()];
    let mut p2m = P2m::new();
    let t = Instant::now();
    let mut poisson = FreeSpacePoisson2::new(grid.nx, grid.ny, h);
    println!(
        "free-space plan + Green's function FFT: {:.3} s (once per grid size)",
        t.elapsed().as_secs_f64()
    );
    let reps = 10;
    let t_cover = best_of(reps, || GridSpec2::covering(&x, &y, h, cfg.margin));
    let t_p2m = best_of(reps, || {
        p2m.p2m_2d(&grid, Boundary::Free, &x, &y, &g, &mut omega)
    });
    let t_fft = best_of(reps, || poisson.solve_psi(&omega, &mut psi));
    let t_fd = best_of(reps, || {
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
    });
    let t_grad = best_of(reps, || {
        max_velocity_gradient(&ug, &vg, grid.nx, grid.ny, h, Boundary::Free)
    });
    let t_m2p = best_of(reps, || {
        m2p_2d(&grid, Boundary::Free, [&ug, &vg], &x, &y, [&mut u, &mut v])
    });
    let mut rm = Remesher2::new();
    let mut out = ParticleBuffers2::default();
    let t_remesh = best_of(reps, || {
        rm.remesh(&grid, Boundary::Free, &x, &y, &g, cfg.cutoff, &mut out)
    });
    // Right after remeshing (the solver's first stage) the particles sit on
    // the lattice: the P2M is a copy of the nodal field and the M2P a read
    // of the nodal velocity.
    let lattice = grid;
    let nodal = omega.clone();
    let t_copy = best_of(reps, || {
        copy_lattice_window(&lattice, &nodal, &grid, &mut omega, 1.0 / (h * h))
    });
    let t_nodes = best_of(reps, || {
        m2p_2d_at_nodes(&grid, Boundary::Free, [&ug, &vg], &x, &y, [&mut u, &mut v])
    });
    let add = |a: (f64, f64), b: (f64, f64)| (a.0 + b.0, a.1 + b.1);
    // The solver finds the covering grids' bounds in the passes that write
    // the positions: the min/max pass is shown but not counted.
    let stage = add(add(add(t_p2m, t_fft), t_fd), t_m2p);
    let stage1 = add(add(add(t_copy, t_fft), t_fd), t_nodes);
    println!("per velocity evaluation: best wall ms | CPU ms / thread (= idle 2-core estimate)");
    let row =
        |name: &str, t: (f64, f64)| println!("  {name:<16}{:8.2} | {:8.2}", 1e3 * t.0, 1e3 * t.1);
    row("covering grid", t_cover);
    row("P2M (16/part.)", t_p2m);
    row("FFT Poisson", t_fft);
    row("4th-order curl", t_fd);
    row("M2P u,v", t_m2p);
    row("= stage", stage);
    row("lattice copy", t_copy);
    row("M2P at nodes", t_nodes);
    row("= first stage", stage1);
    row("max|grad u|", t_grad);
    row("remesh", t_remesh);
    let step = add(
        add(add((2.0 * stage.0, 2.0 * stage.1), stage1), t_grad),
        t_remesh,
    );
    println!(
        "sum of parts for one RK3 step: {:.1} | {:.1} ms; FFTs alone {:.1} | {:.1} ms; ratio {:.2} | {:.2}",
        1e3 * step.0,
        1e3 * step.1,
        3e3 * t_fft.0,
        3e3 * t_fft.1,
        step.0 / (3.0 * t_fft.0),
        step.1 / (3.0 * t_fft.1)
    );

    // Whole solver step (stable_dt evaluation reused as stage 1). The square
    // patch above rotates and outgrows 1024^2 within a step; an axisymmetric
    // Gaussian vortex whose 1e-8 cut-off radius is 500 cells keeps its
    // support, so the solver runs on a 1024^2 grid throughout.
    let s = 500.0 * h / (2.0f64 * 18.42).sqrt();
    let mut solver = VortexSolver2::from_vorticity(cfg, [0.0, 1.0, 0.0, 1.0], |x, y| {
        (-((x - 0.5).powi(2) + (y - 0.5).powi(2)) / (2.0 * s * s)).exp()
    })
    .unwrap();
    let (gs, _) = solver.grid_vorticity().unwrap();
    println!(
        "disc vortex: {} particles, grid {} x {}",
        solver.len(),
        gs.nx,
        gs.ny
    );
    let dt = solver.stable_dt().unwrap().dt;
    solver.step(dt).unwrap(); // warm-up: builds the cached plans
                              // Each step is followed by its floor, three FFT Poisson solves on a grid
                              // of the same size, so that both see the same machine load; the ratio
                              // is taken per pair and the median reported (the machine is shared).
    assert_eq!(
        (gs.nx, gs.ny),
        (grid.nx, grid.ny),
        "same grid as the FFT timing"
    );
    let threads = rayon::current_num_threads() as f64;
    let mut best = f64::INFINITY;
    let mut best_t = None;
    let nsteps = 8;
    let (mut wall_ratios, mut cpu_ratios, mut step_cpus) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..nsteps {
        let (t, c0) = (Instant::now(), cpu_time());
        let dt = solver.stable_dt().unwrap().dt;
        let r = solver.step(dt).unwrap();
        let (e, ec) = (t.elapsed().as_secs_f64(), (cpu_time() - c0) / threads);
        let (t, c0) = (Instant::now(), cpu_time());
        for _ in 0..3 {
            poisson.solve_psi(&omega, &mut psi);
        }
        let (f, fc) = (t.elapsed().as_secs_f64(), (cpu_time() - c0) / threads);
        wall_ratios.push(e / f);
        cpu_ratios.push(ec / fc);
        step_cpus.push(ec);
        if e < best {
            best = e;
            best_t = Some(r.timings);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let step_cpu = median(&mut step_cpus);
    let (wall_ratio, cpu_ratio) = (median(&mut wall_ratios), median(&mut cpu_ratios));
    let tm = best_t.unwrap();
    let (gs, _) = solver.grid_vorticity().unwrap();
    println!(
        "after {} steps: {} particles, grid {} x {}",
        nsteps + 1,
        solver.len(),
        gs.nx,
        gs.ny
    );
    println!(
        "solver phases (ms, {} evaluations): grid {:.1}, P2M {:.1}, Poisson FFT {:.1}, differencing {:.1}, M2P {:.1}, RK update {:.1}, remesh {:.1}, diagnostics {:.1}",
        tm.evaluations,
        1e3 * tm.grid,
        1e3 * tm.p2m,
        1e3 * tm.poisson,
        1e3 * tm.differencing,
        1e3 * tm.m2p,
        1e3 * tm.update,
        1e3 * tm.remesh,
        1e3 * tm.diagnostics
    );
    println!(
        "VortexSolver2: one RK3 step (3 evaluations + remesh + diagnostics), {} particles: best wall {:.1} ms, median CPU/thread {:.1} ms; step / its 3 FFT solves, median of {nsteps} interleaved pairs: wall {wall_ratio:.2} x, CPU {cpu_ratio:.2} x (range {:.2}..{:.2})",
        solver.len(),
        1e3 * best,
        1e3 * step_cpu,
        cpu_ratios[0],
        cpu_ratios[nsteps - 1]
    );

    // Direct Biot-Savart, N = 1e4.
    let nd = 10_000;
    let mut r = SplitMix64::new(1);
    let bx: Vec<f64> = (0..nd).map(|_| r.uniform(-1.0, 1.0)).collect();
    let by: Vec<f64> = (0..nd).map(|_| r.uniform(-1.0, 1.0)).collect();
    let bg: Vec<f64> = (0..nd).map(|_| r.uniform(-1.0, 1.0)).collect();
    let src = Blobs {
        x: &bx,
        y: &by,
        gamma: &bg,
        sigma: 0.02,
    };
    let (mut du, mut dv) = (vec![0.0; nd], vec![0.0; nd]);
    let (td, tdc) = best_of(8, || biot_savart_2d(&src, &bx, &by, &mut du, &mut dv));
    let mut gr = vec![vec![0.0; nd]; 4];
    let (tg, tgc) = best_of(3, || {
        let [a, b, c, d] = &mut gr[..] else {
            unreachable!()
        };
        biot_savart_2d_with_gradient(&src, &bx, &by, [&mut du, &mut dv], [a, b, c, d])
    });
    let pairs = (nd * nd) as f64;
    println!(
        "direct Biot-Savart N = {nd}: best wall {:.1} ms = {:.3e} pairs/s (CPU/thread {:.3e} pairs/s); with gradients {:.1} ms = {:.3e} pairs/s (CPU/thread {:.3e})",
        1e3 * td,
        pairs / td,
        pairs / tdc,
        1e3 * tg,
        pairs / tg,
        pairs / tgc
    );
    // Against the machine's floating-point peak, measured here with
    // independent fused multiply-adds on the widest vectors the CPU has.
    let peak = measured_peak_flops();
    let flops = FLOPS_PER_PAIR * pairs / tdc;
    println!(
        "  {FLOPS_PER_PAIR} flops per pair: {:.1} GFLOP/s (CPU time) of a measured peak {:.1} GFLOP/s ({} threads, {:?}) = {:.0}% of peak",
        flops / 1e9,
        peak / 1e9,
        rayon::current_num_threads(),
        partiflow::core::isa::detected_isa(),
        100.0 * flops / peak
    );
}

/// Floating-point operations of one velocity pair interaction as counted in
/// `core::biot_savart` (dx, dy: 2; r^2 and its scaling: 4; exp: 34; the
/// kernel factor (1 - e)/a: 2; times Gamma: 1; accumulation: 4), not counting
/// the small-`a` series branch that the vector code also evaluates.
const FLOPS_PER_PAIR: f64 = 47.0;

/// Peak double-precision flop rate of all rayon threads on idle cores: each runs chains of
/// independent FMAs (2 flops each) on 8-lane AVX-512 vectors (4-lane AVX2
/// where AVX-512 is missing).
fn measured_peak_flops() -> f64 {
    use rayon::prelude::*;
    const ITERS: usize = 200_000_000;
    let threads = rayon::current_num_threads();
    // Each thread returns the number of flops per iteration it ran. CPU
    // time per thread, as for the kernels, so that other processes on a
    // shared machine do not lower the peak.
    let c0 = cpu_time();
    let per_iter: f64 = (0..threads)
        .into_par_iter()
        .map(|_| fma_chains(ITERS))
        .sum();
    per_iter * ITERS as f64 / ((cpu_time() - c0) / threads as f64)
}

/// Runs `iters` rounds of 12 independent vector FMAs; returns the flops of
/// one round (0 on CPUs without AVX2/FMA, where no peak is measured).
fn fma_chains(iters: usize) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F detected.
            return unsafe { fma_chains_avx512(iters) };
        }
        if std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: AVX2/FMA detected.
            return unsafe { fma_chains_avx2(iters) };
        }
    }
    let _ = iters;
    0.0
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_avx512(iters: usize) -> f64 {
    use std::arch::x86_64::*;
    let a = _mm512_set1_pd(0.999_999);
    let b = _mm512_set1_pd(1e-7);
    let mut acc = [_mm512_set1_pd(1.0); 12];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_pd(*v, a, b);
        }
    }
    let mut s = [0.0f64; 8];
    let tot = acc
        .iter()
        .fold(_mm512_setzero_pd(), |x, y| _mm512_add_pd(x, *y));
    _mm512_storeu_pd(s.as_mut_ptr(), tot);
    std::hint::black_box(s);
    12.0 * 8.0 * 2.0
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains_avx2(iters: usize) -> f64 {
    use std::arch::x86_64::*;
    let a = _mm256_set1_pd(0.999_999);
    let b = _mm256_set1_pd(1e-7);
    let mut acc = [_mm256_set1_pd(1.0); 12];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_pd(*v, a, b);
        }
    }
    let mut s = [0.0f64; 4];
    let tot = acc
        .iter()
        .fold(_mm256_setzero_pd(), |x, y| _mm256_add_pd(x, *y));
    _mm256_storeu_pd(s.as_mut_ptr(), tot);
    std::hint::black_box(s);
    12.0 * 4.0 * 2.0
}
