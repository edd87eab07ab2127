//! Runs a level-set preset from a scene file or inline TOML body and prints
//! the final diagnostics, the wall time and the throughput in band
//! particle-steps per second (release runs of the validation cases: single
//! vortex at h = 1/256, Enright at 100^3).
//!
//! Usage: `cargo run --release --example levelset_run -- SOLVER PRESET END "EXTRA TOML"`;
//! `WINDOW=I,J,R` prints phi / h on the nodes within R of node (I, J) at the end,
//! `DUMP=S` the sign of phi on every S-th node, `HISTORY=1` the area change
//! and interface length of every frame, `PHI_OUT=FILE` writes the final grid
//! phi (little-endian f64, x fastest).
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use partiflow::scene::Scene;
use partiflow::solvers::driver::{run, Plan};
use partiflow::solvers::levelset::{LevelSet, LevelSetConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (solver, preset, end) = (&args[1], &args[2], &args[3]);
    let extra = args
        .get(4)
        .cloned()
        .unwrap_or_default()
        .replace("\\n", "\n");
    let text = format!("name = \"r\"\nsolver = \"{solver}\"\npreset = \"{preset}\"\n{extra}\n[time]\nend = {end}\n");
    let text = if extra.contains("[time]") {
        text.replace(&format!("\n[time]\nend = {end}\n"), "\n")
            .replace("[time]", &format!("[time]\nend = {end}"))
    } else {
        text
    };
    let scene = Scene::parse(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
    let mut solver =
        LevelSet::new(LevelSetConfig::from_scene(&scene).unwrap_or_else(|e| panic!("{e}")));
    let end: f64 = end.parse().unwrap();
    let plan = Plan {
        // 21 frames, for the mean particle count.
        frame_times: if end > 0.0 {
            (0..=20).map(|k| end * k as f64 / 20.0).collect()
        } else {
            vec![0.0]
        },
        dt: scene.time.dt,
        fields: vec!["phi".into()],
    };
    let mut frames = Vec::new();
    let t0 = Instant::now();
    let r = run(
        &mut solver,
        &plan,
        &mut frames,
        &AtomicBool::new(false),
        &mut |_| {},
    )
    .unwrap();
    let wall = t0.elapsed().as_secs_f64();
    println!("outcome {:?}", r.outcome);
    println!("wall {wall:.3} s");
    if let Some((_, d)) = frames.first() {
        println!("initial {:?}", d.0);
    }
    if let Some((_, d)) = frames.last() {
        println!("final {:?}", d.0);
    }
    if std::env::var("HISTORY").is_ok() {
        for (_, d) in &frames {
            let get = |k: &str| d.get(k).unwrap_or(f64::NAN);
            println!(
                "t {:.2} area_change {:+.4e} length {:.4}",
                get("t"),
                get("area_change"),
                get("interface_length")
            );
        }
    }
    // Throughput of whole steps: band particles (the mean over the frames)
    // times steps over the wall time.
    let counts: Vec<f64> = frames
        .iter()
        .filter_map(|(_, d)| d.get("n_particles"))
        .collect();
    if let (Some(steps), false) = (
        frames.last().and_then(|(_, d)| d.get("step")),
        counts.is_empty(),
    ) {
        let mean = counts.iter().sum::<f64>() / counts.len() as f64;
        println!(
            "{:.3e} band particle-steps/s ({steps} steps, {mean:.0} particles on average)",
            mean * steps / wall
        );
    }
    if let Ok(w) = std::env::var("WINDOW") {
        let w: Vec<usize> = w.split(',').map(|v| v.parse().unwrap()).collect();
        let g = solver.phi_grid();
        for j in (w[1] - w[2]..=w[1] + w[2]).rev() {
            let row: Vec<String> = (w[0] - w[2]..=w[0] + w[2])
                .map(|i| format!("{:6.2}", g.values[i + g.nx * j] / g.spacing))
                .collect();
            println!("{j:4} {}", row.join(" "));
        }
    }
    if let Ok(path) = std::env::var("PHI_OUT") {
        // The grid phi as little-endian f64, x fastest.
        let g = solver.phi_grid();
        let bytes: Vec<u8> = g.values.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(&path, bytes).unwrap();
    }
    if let Ok(step) = std::env::var("DUMP") {
        let step: usize = step.parse().unwrap();
        let g = solver.phi_grid();
        for j in (0..g.ny).rev().step_by(step) {
            let row: String = (0..g.nx)
                .step_by(step)
                .map(|i| {
                    if g.values[i + g.nx * j] < 0.0 {
                        '#'
                    } else {
                        '.'
                    }
                })
                .collect();
            println!("{row}");
        }
    }
}
