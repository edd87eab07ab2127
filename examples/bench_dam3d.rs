//! 3D dam break throughput of `sph3d`: particle-steps per second, of the
//! fluid particles (the count peers report) and of all particles (fluid +
//! wall), by wall clock and by CPU time of the process (user + system, all
//! threads), the mean time step and the share of each stage, for `wcsph`
//! and `dfsph`. Threads: set `RAYON_NUM_THREADS`. Each step runs on a
//! thread of the pool, as in the solver driver.
//!
//! `cargo run --release --example bench_dam3d -- [steps] [method] [spacings] [keys]`
//! with `method` one of `wcsph`, `dfsph`, `both` (default), `spacings` a
//! comma-separated list of `resolution.h` (default `1/17,1/29,1/37`: about
//! 1e4, 5e4 and 1e5 fluid particles) and `keys` more `[method]` keys,
//! separated by `;` (e.g. `h_ratio = 1.0;kernel = "cubic_spline"`, the
//! support of SPlisHSPlasH's default kernel: 2 spacings). The peers' scripts in `benches/`
//! take the same spacing and the mean time step printed here.
use partiflow::scene::Scene;
use partiflow::solvers::sph::liquid::{Liquid, LiquidConfig};
use partiflow::solvers::Solver;

fn main() {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(20);
    let methods: Vec<&str> = match args.next().as_deref() {
        Some("wcsph") => vec!["wcsph"],
        Some("dfsph") => vec!["dfsph"],
        _ => vec!["wcsph", "dfsph"],
    };
    let spacings: Vec<f64> = args
        .next()
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| vec![1.0 / 17.0, 1.0 / 29.0, 1.0 / 37.0]);
    let keys: String = args.next().unwrap_or_default().replace(';', "\n");
    println!("threads {}", rayon::current_num_threads());
    for method in methods {
        for &dx in &spacings {
            let text = format!(
                "name = \"b\"\nsolver = \"sph3d\"\npreset = \"dam_break\"\n[resolution]\nh = {dx}\n[time]\nend = 1.0\n[method]\npressure = \"{method}\"\n{keys}"
            );
            let scene = Scene::parse(&text).unwrap();
            let mut s = Liquid::<3>::new(LiquidConfig::<3>::from_scene(&scene).unwrap());
            let n = s.n_particles();
            let fluid = s.fluid_state().len();
            // Warm up into the flow, then time.
            for _ in 0..3 {
                step(&mut s);
            }
            let t0 = s.stage_seconds();
            let (mut iters, mut div) = (0, 0);
            let start = std::time::Instant::now();
            let (cpu0, t_start) = (cpu_seconds(), s.time());
            for _ in 0..steps {
                step(&mut s);
                let r = s.solve_report();
                iters += r.iterations;
                div += r.divergence_iterations;
            }
            let wall = start.elapsed().as_secs_f64();
            let cpu = cpu_seconds() - cpu0;
            let mean_dt = (s.time() - t_start) / steps as f64;
            let t1 = s.stage_seconds();
            let stages: Vec<String> = t0
                .iter()
                .zip(&t1)
                .map(|((name, a), (_, b))| format!("{name} {:.1}%", 100.0 * (b - a) / wall))
                .collect();
            let solves = if method == "dfsph" {
                format!(
                    ", iterations {:.1} + {:.1} per step",
                    iters as f64 / steps as f64,
                    div as f64 / steps as f64
                )
            } else {
                String::new()
            };
            let (fs, ps) = ((fluid * steps) as f64, (n * steps) as f64);
            println!(
                "{method} dx {dx:.5} fluid {fluid} total {n} dt {mean_dt:.3e}: fluid particle-steps/s {:.3e} wall, {:.3e} per CPU-second ({:.2} cores busy); all particle-steps/s {:.3e} wall; t = {:.3}{solves}; {}",
                fs / wall,
                fs / cpu,
                cpu / wall,
                ps / wall,
                s.time(),
                stages.join(", ")
            );
        }
    }
}

/// One step at the stable time step, on a thread of rayon's pool, as the
/// solver driver runs it (each parallel loop then splits across the pool
/// directly instead of waking it).
fn step(s: &mut Liquid<3>) {
    rayon::scope(|_| {
        let dt = s.stable_dt();
        s.step(dt);
    });
}

/// CPU seconds of this process (user + system, all threads) from
/// `/proc/self/stat` (0 where it cannot be read).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // After the command name (which ends with ')'), utime and stime are
    // fields 14 and 15 of the line, in clock ticks (100 per second).
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |k: usize| {
        f.get(k - 3)
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(14) + ticks(15)) / 100.0
}
