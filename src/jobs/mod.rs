//! Jobs: the persistent [`store`], the queue and the worker pool that runs
//! solvers off the async runtime, cancellation, progress and events, and
//! the live byte stream of each job's MCAP log.
//!
//! Life of a job: `SubmitJob` validates the scene and stores the job as
//! queued; a worker claims it, builds the solver and runs the driver on a
//! blocking thread (the solver's own loops use rayon), writing
//! `results/<id>.mcap` in the data directory; progress and events go to the
//! store and to subscribers; the job ends succeeded, failed (with the
//! guard's diagnosis) or cancelled. A job that was running when the server
//! died is re-queued when it starts again.
pub mod store;
mod stream;

pub use stream::{read_result, stream_log, Chunk, CHUNK_SIZE};

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::{broadcast, watch, Notify};

pub use store::{FrameRow, JobRecord, JobState, JobStore, ProgressUpdate, SqliteStore, StoreError};

use crate::output::{diagnostics_json, LogInfo, McapLog};
use crate::scene::{Scene, SceneError};
use crate::solvers::driver::{self, FrameSink, Outcome, Plan};
use crate::solvers::{self, Diagnostics, Frame};

/// Errors of the job service.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The scene is invalid.
    #[error("{0}")]
    Scene(#[from] SceneError),
    /// No job has this id.
    #[error("no job with id {0:?}")]
    NotFound(String),
    /// The job exists but has no result file.
    #[error("job {0} has no result: it never started")]
    NoResult(String),
    /// The scene's estimated cost exceeds the server's limits.
    #[error("{0}")]
    TooLarge(String),
    /// The job is in a state that does not allow the request.
    #[error("{0}")]
    NotReady(String),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Reading or writing a result failed.
    #[error("result file: {0}")]
    Io(#[from] std::io::Error),
}

/// What changed about a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// The state changed.
    StateChanged,
    /// Progress was made.
    Progress,
    /// A frame was written.
    FrameWritten,
}

/// A change of one job, with the job after it.
#[derive(Debug, Clone)]
pub struct JobEvent {
    /// What changed.
    pub kind: EventKind,
    /// The job after the change.
    pub job: JobRecord,
}

/// Bytes of a running job's log that are final, and whether it is closed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Committed {
    /// Bytes from the start of the file that will not change.
    pub bytes: u64,
    /// The log is finished (or abandoned); no more bytes will come.
    pub done: bool,
}

/// Why a running job is asked to stop.
const STOP_NONE: u8 = 0;
const STOP_CANCEL: u8 = 1;
const STOP_SHUTDOWN: u8 = 2;

struct Live {
    stop: Arc<AtomicBool>,
    reason: Arc<AtomicU8>,
    committed: watch::Receiver<Committed>,
}

/// How the service runs.
#[derive(Debug, Clone)]
pub struct Config {
    /// Directory of the store and the results.
    pub data_dir: PathBuf,
    /// Jobs run at once.
    pub workers: usize,
    /// Largest particle count a scene may start with.
    pub max_particles: u64,
    /// Largest estimated peak memory of one job, in bytes.
    pub max_memory: u64,
}

impl Config {
    /// Defaults for `data_dir`: one worker per two cores, at most 10^8
    /// particles and three quarters of the machine's memory per job.
    pub fn new(data_dir: impl Into<PathBuf>) -> Config {
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        Config {
            data_dir: data_dir.into(),
            workers: (cores / 2).max(1),
            max_particles: 100_000_000,
            max_memory: physical_memory().map_or(8 << 30, |m| m / 4 * 3),
        }
    }
}

/// Total physical memory in bytes, where the system tells.
pub fn physical_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: u64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// The job service: shared by the API handlers and the workers.
pub struct Jobs {
    store: Arc<dyn JobStore>,
    data_dir: PathBuf,
    results: PathBuf,
    events: broadcast::Sender<JobEvent>,
    live: Mutex<HashMap<String, Live>>,
    wake: Notify,
    shutting_down: AtomicBool,
    frames_written: AtomicU64,
    workers: usize,
    max_particles: u64,
    max_memory: u64,
}

/// Unix milliseconds now.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Validates a scene as `SubmitJob` and `partiflow validate` do: the generic
/// sections, then the solver's own. Returns the scene and its configuration.
pub fn validate(text: &str) -> Result<(Scene, Box<dyn solvers::Configured>), SceneError> {
    let scene = Scene::parse(text)?;
    let configured = solvers::configure(&scene)?;
    Ok((scene, configured))
}

impl Jobs {
    /// Opens the store in `config.data_dir` (creating it), re-queues the jobs
    /// that were running when the previous server stopped, and returns the
    /// service. Call [`Jobs::spawn_workers`] to start running jobs.
    pub fn open(config: &Config) -> Result<Arc<Jobs>, JobError> {
        std::fs::create_dir_all(config.data_dir.join("results"))?;
        let store = SqliteStore::open(&config.data_dir.join("jobs.sqlite"))?;
        Self::with_store(Arc::new(store), config)
    }

    /// The service over any store.
    pub fn with_store(store: Arc<dyn JobStore>, config: &Config) -> Result<Arc<Jobs>, JobError> {
        let results = config.data_dir.join("results");
        std::fs::create_dir_all(&results)?;
        let requeued = store
            .requeue_running("interrupted: the server stopped while this job ran; re-queued")?;
        for id in &requeued {
            tracing::warn!(job = %id, "re-queued a job that was running when the server stopped");
        }
        let (events, _) = broadcast::channel(1024);
        Ok(Arc::new(Jobs {
            store,
            data_dir: config.data_dir.clone(),
            results,
            events,
            live: Mutex::new(HashMap::new()),
            wake: Notify::new(),
            shutting_down: AtomicBool::new(false),
            frames_written: AtomicU64::new(0),
            workers: config.workers.max(1),
            max_particles: config.max_particles,
            max_memory: config.max_memory,
        }))
    }

    /// The store.
    pub fn store(&self) -> &dyn JobStore {
        &*self.store
    }

    /// Number of workers.
    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Frames written since the server started.
    pub fn frames_written(&self) -> u64 {
        self.frames_written.load(Ordering::Relaxed)
    }

    /// Jobs running now.
    pub fn running(&self) -> usize {
        self.live.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// The data directory.
    pub fn data_dir(&self) -> &std::path::Path {
        &self.data_dir
    }

    /// Path of a job's result file.
    pub fn result_path(&self, id: &str) -> PathBuf {
        self.results.join(format!("{id}.mcap"))
    }

    /// Subscribes to the events of every job.
    pub fn subscribe(&self) -> broadcast::Receiver<JobEvent> {
        self.events.subscribe()
    }

    fn emit(&self, kind: EventKind, job: JobRecord) {
        // No subscriber is fine.
        let _ = self.events.send(JobEvent { kind, job });
    }

    /// A job by id.
    pub fn get(&self, id: &str) -> Result<JobRecord, JobError> {
        self.store
            .get(id)?
            .ok_or_else(|| JobError::NotFound(id.to_string()))
    }

    /// Validates and queues a scene, refusing one whose estimate exceeds
    /// the limits (before anything is allocated).
    pub fn submit(&self, scene_toml: &str) -> Result<JobRecord, JobError> {
        let (scene, configured) = validate(scene_toml)?;
        let estimate = solvers::cost(&scene, configured.as_ref());
        if estimate.particles as u64 > self.max_particles {
            return Err(JobError::TooLarge(format!(
                "the scene starts with {} particles; this server's limit is {} (--max-particles)",
                estimate.particles, self.max_particles
            )));
        }
        if estimate.memory_bytes > self.max_memory {
            return Err(JobError::TooLarge(format!(
                "the scene needs an estimated {:.2} GB; this server's limit is {:.2} GB (--max-memory)",
                estimate.memory_bytes as f64 / 1e9,
                self.max_memory as f64 / 1e9
            )));
        }
        let job = JobRecord {
            id: uuid::Uuid::now_v7().simple().to_string(),
            state: JobState::Queued,
            progress: 0.0,
            error: String::new(),
            scene_toml: scene_toml.to_string(),
            scene_name: scene.name.clone(),
            solver: scene.solver.clone(),
            submitted_at_ms: now_ms(),
            started_at_ms: None,
            finished_at_ms: None,
            frames: 0,
            steps: 0,
            sim_time: 0.0,
            end_time: scene.time.end,
            attempts: 0,
            result_bytes: 0,
            estimate,
        };
        self.store.insert(&job)?;
        tracing::info!(job = %job.id, scene = %job.scene_name, "queued");
        self.emit(EventKind::StateChanged, job.clone());
        self.wake.notify_one();
        Ok(job)
    }

    /// Cancels a queued job at once, or asks a running one to stop at its
    /// next step (its log is then closed properly). Finished jobs are
    /// returned unchanged.
    pub fn cancel(&self, id: &str) -> Result<JobRecord, JobError> {
        let job = self.get(id)?;
        match job.state {
            JobState::Queued => {
                if self.store.cancel_queued(id, now_ms())? {
                    let job = self.get(id)?;
                    self.emit(EventKind::StateChanged, job.clone());
                    return Ok(job);
                }
                // Claimed in between: it is running now.
                self.signal_stop(id, STOP_CANCEL);
                self.get(id)
            }
            JobState::Running => {
                self.signal_stop(id, STOP_CANCEL);
                Ok(job)
            }
            _ => Ok(job),
        }
    }

    fn signal_stop(&self, id: &str, reason: u8) {
        if let Some(live) = self.live.lock().unwrap_or_else(|e| e.into_inner()).get(id) {
            live.reason.store(reason, Ordering::SeqCst);
            live.stop.store(true, Ordering::SeqCst);
        }
    }

    /// The committed-bytes channel of a running job.
    pub fn follow(&self, id: &str) -> Option<watch::Receiver<Committed>> {
        self.live
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
            .map(|l| l.committed.clone())
    }

    /// Starts the worker pool on the current tokio runtime.
    pub fn spawn_workers(self: &Arc<Self>) -> Vec<tokio::task::JoinHandle<()>> {
        (0..self.workers)
            .map(|w| {
                let jobs = self.clone();
                tokio::spawn(async move { jobs.worker(w).await })
            })
            .collect()
    }

    async fn worker(self: Arc<Self>, index: usize) {
        loop {
            if self.shutting_down.load(Ordering::SeqCst) {
                return;
            }
            let claimed = {
                let jobs = self.clone();
                tokio::task::spawn_blocking(move || jobs.store.claim_next(now_ms())).await
            };
            match claimed {
                Ok(Ok(Some(job))) => {
                    let jobs = self.clone();
                    // The solver runs on a blocking thread (and rayon), never
                    // on the runtime's threads, so the API stays responsive.
                    let id = job.id.clone();
                    if let Err(e) = tokio::task::spawn_blocking(move || jobs.run_job(job)).await {
                        tracing::error!(worker = index, job = %id, "job runner panicked: {e}");
                        let _ = self.store.finish(
                            &id,
                            JobState::Failed,
                            &format!("internal error: the job runner panicked: {e}"),
                            now_ms(),
                            &ProgressUpdate {
                                progress: 0.0,
                                steps: 0,
                                frames: 0,
                                sim_time: 0.0,
                                result_bytes: 0,
                            },
                        );
                        self.live
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .remove(&id);
                    }
                }
                Ok(Ok(None)) => {
                    // Woken by a submission, or poll again after a while.
                    let _ =
                        tokio::time::timeout(Duration::from_secs(1), self.wake.notified()).await;
                }
                Ok(Err(e)) => {
                    tracing::error!(worker = index, "claiming a job failed: {e}");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
                Err(e) => {
                    tracing::error!(worker = index, "claim task failed: {e}");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }

    /// Stops the workers: running jobs stop at their next step, close their
    /// logs, and go back to the queue, to run again on the next start.
    pub fn shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        let ids: Vec<String> = self
            .live
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .keys()
            .cloned()
            .collect();
        for id in ids {
            self.signal_stop(&id, STOP_SHUTDOWN);
        }
        self.wake.notify_waiters();
    }

    /// Runs one claimed job to its end (blocking).
    fn run_job(&self, job: JobRecord) {
        let id = job.id.clone();
        tracing::info!(job = %id, attempt = job.attempts, "running");
        let stop = Arc::new(AtomicBool::new(false));
        let reason = Arc::new(AtomicU8::new(STOP_NONE));
        let (committed_tx, committed_rx) = watch::channel(Committed::default());
        self.live.lock().unwrap_or_else(|e| e.into_inner()).insert(
            id.clone(),
            Live {
                stop: stop.clone(),
                reason: reason.clone(),
                committed: committed_rx,
            },
        );
        if self.shutting_down.load(Ordering::SeqCst) {
            reason.store(STOP_SHUTDOWN, Ordering::SeqCst);
            stop.store(true, Ordering::SeqCst);
        }
        self.emit(EventKind::StateChanged, job.clone());

        let committed_tx = Arc::new(committed_tx);
        let outcome = self.execute(&job, &stop, committed_tx.clone());
        let bytes = committed_tx.borrow().bytes;
        committed_tx.send_replace(Committed { bytes, done: true });

        let (state, error, mut progress) = match outcome {
            Ok((report_outcome, p)) => match report_outcome {
                Outcome::Completed => (JobState::Succeeded, String::new(), p),
                Outcome::Cancelled if reason.load(Ordering::SeqCst) == STOP_SHUTDOWN => (
                    JobState::Queued,
                    "interrupted: the server shut down while this job ran; re-queued".to_string(),
                    p,
                ),
                Outcome::Cancelled => (JobState::Cancelled, String::new(), p),
                Outcome::Failed { failure, step, t } => (
                    JobState::Failed,
                    format!("unstable: {} at step {step} (t = {t:.6})", failure),
                    p,
                ),
            },
            Err((message, p)) => (JobState::Failed, message, p),
        };
        progress.result_bytes = bytes;
        if state == JobState::Succeeded {
            progress.progress = 1.0;
        }
        if let Err(e) = self.store.finish(&id, state, &error, now_ms(), &progress) {
            tracing::error!(job = %id, "recording the end of the job failed: {e}");
        }
        self.live
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&id);
        tracing::info!(job = %id, state = state.as_str(), error = %error, "finished");
        if let Ok(job) = self.get(&id) {
            self.emit(EventKind::StateChanged, job);
        }
    }

    /// Builds the solver and runs the driver into the job's log. Returns the
    /// outcome, or a failure message; both with the progress reached.
    #[allow(clippy::type_complexity)]
    fn execute(
        &self,
        job: &JobRecord,
        stop: &AtomicBool,
        committed: Arc<watch::Sender<Committed>>,
    ) -> Result<(Outcome, ProgressUpdate), (String, ProgressUpdate)> {
        let mut progress = ProgressUpdate {
            progress: 0.0,
            steps: 0,
            frames: 0,
            sim_time: 0.0,
            result_bytes: 0,
        };
        let (scene, configured) = match validate(&job.scene_toml) {
            Ok(v) => v,
            Err(e) => return Err((format!("invalid scene: {e}"), progress)),
        };
        let path = self.result_path(&job.id);
        let file = match File::create(&path) {
            Ok(f) => f,
            Err(e) => return Err((format!("creating {}: {e}", path.display()), progress)),
        };
        let plan = Plan {
            frame_times: scene.frame_times(),
            dt: scene.time.dt,
            fields: configured.fields().to_vec(),
        };
        let info = LogInfo {
            name: &scene.name,
            solver: &scene.solver,
            scene_toml: &scene.source,
            precision: scene.output.precision,
            compression: scene.output.compression,
        };
        let on_commit = {
            let committed = committed.clone();
            Box::new(move |bytes| {
                committed.send_replace(Committed { bytes, done: false });
            })
        };
        let log = match McapLog::create(BufWriter::with_capacity(1 << 20, file), &info, on_commit) {
            Ok(log) => log,
            Err(e) => return Err((e.to_string(), progress)),
        };
        let mut solver = configured.build();
        let mut sink = JobSink {
            log,
            jobs: self,
            id: &job.id,
            frame: 0,
        };
        let mut last_update = Instant::now();
        let mut on_progress = |p: &driver::Progress| {
            progress = ProgressUpdate {
                progress: p.fraction(),
                steps: p.steps,
                frames: p.frames,
                sim_time: p.t,
                result_bytes: committed.borrow().bytes,
            };
            // Frames always; plain steps at most a few times a second.
            if p.frame_written || last_update.elapsed() >= Duration::from_millis(250) {
                last_update = Instant::now();
                if let Err(e) = self.store.update_progress(&job.id, &progress) {
                    tracing::warn!(job = %job.id, "recording progress failed: {e}");
                }
                let mut snapshot = job.clone();
                snapshot.state = JobState::Running;
                snapshot.progress = progress.progress;
                snapshot.steps = progress.steps;
                snapshot.frames = progress.frames;
                snapshot.sim_time = progress.sim_time;
                snapshot.result_bytes = progress.result_bytes;
                let kind = if p.frame_written {
                    EventKind::FrameWritten
                } else {
                    EventKind::Progress
                };
                self.emit(kind, snapshot);
            }
        };
        let report = driver::run(solver.as_mut(), &plan, &mut sink, stop, &mut on_progress);
        let finished = sink.log.finish();
        match (report, finished) {
            (Ok(report), Ok(_)) => {
                progress.steps = report.steps;
                progress.frames = report.frames;
                progress.sim_time = report.t;
                Ok((report.outcome, progress))
            }
            (Err(e), _) => Err((format!("writing the result failed: {e}"), progress)),
            (Ok(_), Err(e)) => Err((format!("closing the result failed: {e}"), progress)),
        }
    }
}

/// Writes frames to the job's log and their diagnostics to the store.
struct JobSink<'a> {
    log: McapLog<BufWriter<File>>,
    jobs: &'a Jobs,
    id: &'a str,
    frame: u64,
}

impl FrameSink for JobSink<'_> {
    fn write_frame(&mut self, frame: &Frame, diagnostics: &Diagnostics) -> std::io::Result<()> {
        self.log.write_frame(frame, diagnostics)?;
        let row = FrameRow {
            index: self.frame,
            t: frame.t,
            diagnostics: diagnostics_json(diagnostics),
        };
        if let Err(e) = self.jobs.store.add_frame(self.id, &row) {
            tracing::warn!(job = %self.id, "recording frame diagnostics failed: {e}");
        }
        self.frame += 1;
        self.jobs.frames_written.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}
