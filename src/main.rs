//! The `partiflow` command line: serve, run, validate, scenes, submit.
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use partiflow::jobs::{self, Jobs};
use partiflow::output::{LogInfo, McapLog};
use partiflow::proto::v1::{self, simulation_service_client::SimulationServiceClient};
use partiflow::solvers::driver::{self, Outcome, Plan};

#[derive(Parser)]
#[command(
    name = "partiflow",
    version,
    about = "Particle methods for fluid mechanics, as a service"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server: gRPC API, HTTP dashboard, job queue and workers.
    Serve {
        /// Directory of the job store and the results.
        #[arg(long, default_value = "./partiflow-data")]
        data_dir: PathBuf,
        /// gRPC listen address (port 0 picks a free port).
        #[arg(long, default_value = "127.0.0.1:50051")]
        grpc: SocketAddr,
        /// HTTP listen address (port 0 picks a free port).
        #[arg(long, default_value = "127.0.0.1:8080")]
        http: SocketAddr,
        /// Jobs run at once (default: one per two cores).
        #[arg(long)]
        workers: Option<usize>,
        /// Refuse scenes that start with more particles than this.
        #[arg(long)]
        max_particles: Option<u64>,
        /// Refuse scenes estimated to need more memory than this (bytes, or with K, M, G).
        #[arg(long, value_parser = parse_bytes)]
        max_memory: Option<u64>,
    },
    /// Run one scene without a server and write its MCAP log.
    Run {
        /// The scene file.
        scene: PathBuf,
        /// Where to write the MCAP log.
        #[arg(long)]
        out: PathBuf,
    },
    /// Check a scene and print what it would run.
    Validate {
        /// The scene file.
        scene: PathBuf,
    },
    /// List the built-in presets and example scenes; print one with --show.
    Scenes {
        /// Print the example scene of this name.
        #[arg(long)]
        show: Option<String>,
    },
    /// Speed against accuracy, and stability maps, of every method.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Submit a scene to a server.
    Submit {
        /// The scene file.
        scene: PathBuf,
        /// The server's gRPC address.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        /// Wait for the job to finish, showing its progress.
        #[arg(long)]
        wait: bool,
        /// Download the result to this file (implies --wait).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Sweep resolutions on every reference problem; time and measure each run.
    Accuracy {
        /// The small sweep (what CI runs; a few minutes on 2 cores).
        #[arg(long)]
        quick: bool,
        /// Directory of results.csv, results.json and the charts.
        #[arg(long)]
        out: PathBuf,
    },
    /// Sweep the knob that breaks each method; classify each run.
    Stability {
        /// The small sweep (what CI runs).
        #[arg(long)]
        quick: bool,
        /// Directory of stability.csv and the stability maps.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Example scenes shipped with the binary.
const EXAMPLES: &[(&str, &str)] = &[
    (
        "single_vortex",
        include_str!("../scenes/single_vortex.toml"),
    ),
    (
        "solid_rotation",
        include_str!("../scenes/solid_rotation.toml"),
    ),
];

fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("partiflow: {}", format!("{e:#}").replace('\n', "\n  "));
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Serve {
            data_dir,
            grpc,
            http,
            workers,
            max_particles,
            max_memory,
        } => {
            let mut config = jobs::Config::new(data_dir);
            if let Some(w) = workers {
                config.workers = w.max(1);
            }
            if let Some(p) = max_particles {
                config.max_particles = p;
            }
            if let Some(m) = max_memory {
                config.max_memory = m;
            }
            serve(config, grpc, http)
        }
        Command::Run { scene, out } => run(&scene, &out),
        Command::Validate { scene } => validate(&scene),
        Command::Scenes { show } => scenes(show.as_deref()),
        Command::Bench { what } => bench(what),
        Command::Submit {
            scene,
            server,
            wait,
            out,
        } => submit(&scene, &server, wait || out.is_some(), out.as_deref()),
    }
}

fn read_scene(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// Parses a byte count such as `8G`, `512M` or `1000000`.
fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (digits, scale) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let scale = match c.to_ascii_uppercase() {
                'K' => 1u64 << 10,
                'M' => 1 << 20,
                'G' => 1 << 30,
                'T' => 1 << 40,
                _ => return Err(format!("unknown unit {c:?} in {s:?}; use K, M, G or T")),
            };
            (&t[..i], scale)
        }
        _ => (t, 1),
    };
    let n: f64 = digits
        .trim()
        .parse()
        .map_err(|_| format!("expected a byte count such as 8G, got {s:?}"))?;
    Ok((n * scale as f64) as u64)
}

fn serve(config: jobs::Config, grpc: SocketAddr, http: SocketAddr) -> Result<ExitCode> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "partiflow=info".into()),
        )
        .init();
    let rt = runtime()?;
    let data_dir = config.data_dir.clone();
    let workers = config.workers;
    rt.block_on(async move {
        let jobs = Jobs::open(&config)
            .with_context(|| format!("opening the data directory {}", data_dir.display()))?;
        let (g, h, bound) = partiflow::api::bind(grpc, http).await?;
        let handles = jobs.spawn_workers();
        println!("listening grpc={} http={}", bound.grpc, bound.http);
        std::io::stdout().flush()?;
        tracing::info!(grpc = %bound.grpc, http = %bound.http, workers, data_dir = %data_dir.display(), "serving");
        let stopping = jobs.clone();
        partiflow::api::serve(jobs, g, h, async move {
            shutdown_signal().await;
            tracing::info!("shutting down: running jobs stop at their next step and are re-queued");
            stopping.shutdown();
        })
        .await?;
        for handle in handles {
            let _ = tokio::time::timeout(Duration::from_secs(30), handle).await;
        }
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(ExitCode::SUCCESS)
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing the SIGTERM handler");
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

fn bar(len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {percent:>3}% {msg}",
        )
        .expect("a valid template"),
    );
    bar
}

fn run(scene_path: &Path, out: &Path) -> Result<ExitCode> {
    let text = read_scene(scene_path)?;
    let (scene, configured) =
        jobs::validate(&text).map_err(|e| anyhow::anyhow!("{}: {e}", scene_path.display()))?;
    let plan = Plan {
        frame_times: scene.frame_times(),
        dt: scene.time.dt,
        fields: configured.fields().to_vec(),
    };
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let info = LogInfo {
        name: &scene.name,
        solver: &scene.solver,
        scene_toml: &scene.source,
        precision: scene.output.precision,
        compression: scene.output.compression,
    };
    let mut log = McapLog::create(std::io::BufWriter::new(file), &info, Box::new(|_| {}))?;
    let mut solver = configured.build();
    let progress = bar(1000);
    let report = driver::run(
        solver.as_mut(),
        &plan,
        &mut log,
        &AtomicBool::new(false),
        &mut |p| {
            progress.set_position((p.fraction() * 1000.0) as u64);
            progress.set_message(format!(
                "t = {:.4} step {} frames {}",
                p.t, p.steps, p.frames
            ));
        },
    )?;
    log.finish()?;
    progress.finish_and_clear();
    match report.outcome {
        Outcome::Completed => {
            eprintln!(
                "{}: {} steps, {} frames in {:.2} s -> {}",
                scene.name,
                report.steps,
                report.frames,
                report.wall_s,
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Outcome::Cancelled => bail!("cancelled"),
        Outcome::Failed { failure, step, t } => {
            bail!(
                "unstable: {failure} at step {step} (t = {t:.6}); frames up to the failure are in {}",
                out.display()
            )
        }
    }
}

fn validate(scene_path: &Path) -> Result<ExitCode> {
    let text = read_scene(scene_path)?;
    match jobs::validate(&text) {
        Ok((scene, configured)) => {
            let cost = partiflow::solvers::cost(&scene, configured.as_ref());
            println!("{}: valid", scene_path.display());
            println!("  name       {}", scene.name);
            println!("  solver     {} / {}", scene.solver, scene.preset);
            println!("  particles  {}", cost.particles);
            println!(
                "  end        {} ({} frames)",
                scene.time.end,
                scene.frame_times().len()
            );
            match (cost.steps, cost.wall_s) {
                (Some(steps), Some(wall)) => {
                    println!("  steps      ~{steps} (~{wall:.1} s on this machine)")
                }
                _ => println!("  steps      set by the solver as it runs"),
            }
            println!("  memory     ~{:.1} MB", cost.memory_bytes as f64 / 1e6);
            println!("  fields     x, y, z, {}", configured.fields().join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            for line in e.errors {
                eprintln!("{}: {line}", scene_path.display());
            }
            Ok(ExitCode::FAILURE)
        }
    }
}

fn scenes(show: Option<&str>) -> Result<ExitCode> {
    if let Some(name) = show {
        let Some((_, text)) = EXAMPLES.iter().find(|(n, _)| *n == name) else {
            let names: Vec<&str> = EXAMPLES.iter().map(|(n, _)| *n).collect();
            bail!(
                "no example scene {name:?}; expected one of {}",
                names.join(", ")
            );
        };
        print!("{text}");
        return Ok(ExitCode::SUCCESS);
    }
    println!("solver     presets");
    println!(
        "advect2d   {}",
        partiflow::solvers::advection::PRESETS.join(", ")
    );
    println!();
    println!("example scenes (partiflow scenes --show NAME > scene.toml):");
    for (name, text) in EXAMPLES {
        let title = text
            .lines()
            .find_map(|l| l.strip_prefix("name = "))
            .unwrap_or("")
            .trim_matches('"');
        println!("  {name:<16} {title}");
    }
    Ok(ExitCode::SUCCESS)
}

fn bench(what: BenchCommand) -> Result<ExitCode> {
    use partiflow::bench;
    match what {
        BenchCommand::Accuracy { quick, out } => {
            eprintln!(
                "{:<16} {:<8} {:<10} {:>10} {:>9} {:>8} {:>10}",
                "case", "solver", "method", "value", "particles", "wall_s", "error"
            );
            let (rows, fits) = bench::accuracy(quick, &mut |r| {
                eprintln!(
                    "{:<16} {:<8} {:<10} {:>10.3e} {:>9} {:>8.3} {:>10.3e}",
                    r.case, r.solver, r.method, r.h, r.n_particles, r.wall_s, r.error
                )
            })?;
            bench::write_accuracy(&out, &rows, &fits)?;
            let mut all_ok = true;
            for f in &fits {
                let verdict = if f.ok() { "ok" } else { "OUT OF RANGE" };
                all_ok &= f.ok();
                match f.expected {
                    Some((lo, hi)) => println!(
                        "{} {}: order {:.2} (expected {lo}..{hi}) {verdict}",
                        f.case, f.method, f.order
                    ),
                    None => println!("{} {}: order {:.2}", f.case, f.method, f.order),
                }
            }
            println!("results in {}", out.display());
            Ok(if all_ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        BenchCommand::Stability { quick, out } => {
            let rows = bench::stability(quick, &mut |r| {
                eprintln!(
                    "{:<8} {:<8} {}={:<8.3e} h={:<8.3e} {:<10} {}",
                    r.solver,
                    r.method,
                    r.knob,
                    r.value,
                    r.h,
                    r.class.as_str(),
                    r.failure
                )
            })?;
            bench::write_stability(&out, &rows)?;
            println!("results in {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn state_name(state: i32) -> &'static str {
    match v1::JobState::try_from(state) {
        Ok(v1::JobState::Queued) => "queued",
        Ok(v1::JobState::Running) => "running",
        Ok(v1::JobState::Succeeded) => "succeeded",
        Ok(v1::JobState::Failed) => "failed",
        Ok(v1::JobState::Cancelled) => "cancelled",
        _ => "unknown",
    }
}

fn submit(scene_path: &Path, server: &str, wait: bool, out: Option<&Path>) -> Result<ExitCode> {
    let text = read_scene(scene_path)?;
    runtime()?.block_on(async move {
        let mut client = SimulationServiceClient::connect(server.to_string())
            .await
            .with_context(|| format!("connecting to {server}"))?;
        let job = match client
            .submit_job(v1::SubmitJobRequest { scene_toml: text })
            .await
        {
            Ok(r) => r.into_inner(),
            Err(s) if s.code() == tonic::Code::InvalidArgument => {
                bail!("{} is invalid:\n{}", scene_path.display(), s.message())
            }
            Err(s) => bail!("submitting: {}", s.message()),
        };
        println!("{}", job.id);
        if !wait {
            return Ok(ExitCode::SUCCESS);
        }
        let progress = bar(1000);
        let mut events = client
            .watch_job(v1::WatchJobRequest { id: job.id.clone() })
            .await?
            .into_inner();
        let mut last = job;
        while let Some(event) = events.message().await? {
            if let Some(j) = event.job {
                progress.set_position((j.progress * 1000.0) as u64);
                progress.set_message(format!(
                    "{} t = {:.4} frames {}",
                    state_name(j.state),
                    j.sim_time,
                    j.frames
                ));
                last = j;
            }
        }
        progress.finish_and_clear();
        let state = state_name(last.state);
        if let Some(out) = out {
            let mut file = tokio::fs::File::create(out)
                .await
                .with_context(|| format!("creating {}", out.display()))?;
            let mut chunks = client
                .download_result(v1::DownloadResultRequest {
                    id: last.id.clone(),
                })
                .await?
                .into_inner();
            use tokio::io::AsyncWriteExt;
            while let Some(chunk) = chunks.message().await? {
                file.write_all(&chunk.data).await?;
            }
            file.flush().await?;
            eprintln!(
                "{} {state}: {} frames -> {}",
                last.id,
                last.frames,
                out.display()
            );
        } else {
            eprintln!("{} {state}: {} frames", last.id, last.frames);
        }
        if last.state == v1::JobState::Succeeded as i32 {
            Ok(ExitCode::SUCCESS)
        } else {
            bail!("job {} {state}: {}", last.id, last.error)
        }
    })
}
