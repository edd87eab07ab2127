//! Persistent job records: the [`JobStore`] trait and its embedded SQLite
//! implementation (WAL), so that jobs and their per-frame diagnostics
//! survive restarts. A networked database can implement the same trait.
use std::path::Path;
use std::sync::Mutex;

use rusqlite::{params, Connection, OptionalExtension, Row};

use crate::solvers::Cost;

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// A worker is running it.
    Running,
    /// Reached its end time.
    Succeeded,
    /// A guard fired, the scene could not be built, or the output failed.
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobState {
    /// Every state, in life order.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    /// Lower-case name, as stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Parses [`JobState::as_str`].
    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|st| st.as_str() == s)
    }

    /// True for states a job never leaves.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

/// One job as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    /// Unique id (time-ordered).
    pub id: String,
    /// Current state.
    pub state: JobState,
    /// Fraction of simulated time done, 0..1.
    pub progress: f64,
    /// Why it failed or was re-queued; empty otherwise.
    pub error: String,
    /// The scene text as submitted.
    pub scene_toml: String,
    /// The scene's `name`.
    pub scene_name: String,
    /// The scene's `solver`.
    pub solver: String,
    /// Unix milliseconds.
    pub submitted_at_ms: i64,
    /// Unix milliseconds of the latest start.
    pub started_at_ms: Option<i64>,
    /// Unix milliseconds.
    pub finished_at_ms: Option<i64>,
    /// Frames written by the latest attempt.
    pub frames: u64,
    /// Steps taken by the latest attempt.
    pub steps: u64,
    /// Simulated time reached.
    pub sim_time: f64,
    /// The scene's end time.
    pub end_time: f64,
    /// Times a worker started the job.
    pub attempts: u32,
    /// Bytes of the result file committed so far.
    pub result_bytes: u64,
    /// The cost estimated at submission.
    pub estimate: Cost,
}

/// Errors of a job store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database failed.
    #[error("job store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    /// A stored row could not be understood.
    #[error("job store: corrupt row for job {id}: {what}")]
    Corrupt {
        /// The job.
        id: String,
        /// What was wrong.
        what: String,
    },
}

/// Progress of a running job.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProgressUpdate {
    /// Fraction done.
    pub progress: f64,
    /// Steps taken.
    pub steps: u64,
    /// Frames written.
    pub frames: u64,
    /// Simulated time reached.
    pub sim_time: f64,
    /// Result bytes committed.
    pub result_bytes: u64,
}

/// One frame's diagnostics, as stored for the dashboard.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRow {
    /// Frame index from 0.
    pub index: u64,
    /// Simulated time.
    pub t: f64,
    /// The `/diagnostics` JSON of the frame.
    pub diagnostics: String,
}

/// Storage of job records and per-frame diagnostics. Implementations are
/// shared between the async API and the blocking workers; every call is
/// short (a few rows).
pub trait JobStore: Send + Sync {
    /// Stores a new job.
    fn insert(&self, job: &JobRecord) -> Result<(), StoreError>;
    /// A job by id.
    fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// Jobs, newest first, optionally in one state.
    fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, StoreError>;
    /// Atomically moves the oldest queued job to running (attempts + 1,
    /// progress reset, its previous frames dropped) and returns it.
    fn claim_next(&self, now_ms: i64) -> Result<Option<JobRecord>, StoreError>;
    /// Records the progress of a running job.
    fn update_progress(&self, id: &str, p: &ProgressUpdate) -> Result<(), StoreError>;
    /// Moves a running job to a final state (or back to queued).
    fn finish(
        &self,
        id: &str,
        state: JobState,
        error: &str,
        now_ms: i64,
        p: &ProgressUpdate,
    ) -> Result<(), StoreError>;
    /// Cancels a job that is still queued; false if it was not queued.
    fn cancel_queued(&self, id: &str, now_ms: i64) -> Result<bool, StoreError>;
    /// Re-queues every job marked running (after the server died), noting
    /// why in its error; returns their ids.
    fn requeue_running(&self, note: &str) -> Result<Vec<String>, StoreError>;
    /// Appends one frame's diagnostics.
    fn add_frame(&self, id: &str, row: &FrameRow) -> Result<(), StoreError>;
    /// A job's frames, in order.
    fn frames(&self, id: &str) -> Result<Vec<FrameRow>, StoreError>;
    /// Number of jobs in each state.
    fn counts(&self) -> Result<Vec<(JobState, u64)>, StoreError>;
}

/// The embedded store: one SQLite file in WAL mode.
pub struct SqliteStore {
    conn: Mutex<Connection>,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    state TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    error TEXT NOT NULL DEFAULT '',
    scene_toml TEXT NOT NULL,
    scene_name TEXT NOT NULL,
    solver TEXT NOT NULL,
    submitted_at_ms INTEGER NOT NULL,
    started_at_ms INTEGER,
    finished_at_ms INTEGER,
    frames INTEGER NOT NULL DEFAULT 0,
    steps INTEGER NOT NULL DEFAULT 0,
    sim_time REAL NOT NULL DEFAULT 0,
    end_time REAL NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    result_bytes INTEGER NOT NULL DEFAULT 0,
    est_particles INTEGER NOT NULL DEFAULT 0,
    est_steps INTEGER,
    est_wall_s REAL,
    est_memory INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS frames (
    job_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    t REAL NOT NULL,
    diagnostics TEXT NOT NULL,
    PRIMARY KEY (job_id, idx)
);
";

const COLUMNS: &str =
    "id, state, progress, error, scene_toml, scene_name, solver, submitted_at_ms, \
    started_at_ms, finished_at_ms, frames, steps, sim_time, end_time, attempts, result_bytes, \
    est_particles, est_steps, est_wall_s, est_memory";

fn from_row(row: &Row<'_>) -> rusqlite::Result<(JobRecord, String)> {
    let state: String = row.get(1)?;
    Ok((
        JobRecord {
            id: row.get(0)?,
            state: JobState::Queued,
            progress: row.get(2)?,
            error: row.get(3)?,
            scene_toml: row.get(4)?,
            scene_name: row.get(5)?,
            solver: row.get(6)?,
            submitted_at_ms: row.get(7)?,
            started_at_ms: row.get(8)?,
            finished_at_ms: row.get(9)?,
            frames: row.get::<_, i64>(10)? as u64,
            steps: row.get::<_, i64>(11)? as u64,
            sim_time: row.get(12)?,
            end_time: row.get(13)?,
            attempts: row.get::<_, i64>(14)? as u32,
            result_bytes: row.get::<_, i64>(15)? as u64,
            estimate: Cost {
                particles: row.get::<_, i64>(16)? as usize,
                steps: row.get::<_, Option<i64>>(17)?.map(|s| s as u64),
                wall_s: row.get(18)?,
                memory_bytes: row.get::<_, i64>(19)? as u64,
            },
        },
        state,
    ))
}

fn checked((mut job, state): (JobRecord, String)) -> Result<JobRecord, StoreError> {
    job.state = JobState::parse(&state).ok_or_else(|| StoreError::Corrupt {
        id: job.id.clone(),
        what: format!("unknown state {state:?}"),
    })?;
    Ok(job)
}

impl SqliteStore {
    /// Opens (creating if needed) the store at `path`.
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let conn = Connection::open(path)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        conn.execute_batch(SCHEMA)?;
        Ok(SqliteStore {
            conn: Mutex::new(conn),
        })
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave SQLite inconsistent
        // (statements are atomic), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl JobStore for SqliteStore {
    fn insert(&self, j: &JobRecord) -> Result<(), StoreError> {
        self.conn().execute(
            &format!("INSERT INTO jobs ({COLUMNS}) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19, ?20)"),
            params![
                j.id,
                j.state.as_str(),
                j.progress,
                j.error,
                j.scene_toml,
                j.scene_name,
                j.solver,
                j.submitted_at_ms,
                j.started_at_ms,
                j.finished_at_ms,
                j.frames as i64,
                j.steps as i64,
                j.sim_time,
                j.end_time,
                j.attempts as i64,
                j.result_bytes as i64,
                j.estimate.particles as i64,
                j.estimate.steps.map(|s| s as i64),
                j.estimate.wall_s,
                j.estimate.memory_bytes as i64
            ],
        )?;
        Ok(())
    }

    fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let row = self
            .conn()
            .query_row(
                &format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"),
                [id],
                from_row,
            )
            .optional()?;
        row.map(checked).transpose()
    }

    fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn.prepare(&format!(
            "SELECT {COLUMNS} FROM jobs WHERE (?1 IS NULL OR state = ?1) ORDER BY seq DESC LIMIT ?2"
        ))?;
        let rows = stmt.query_map(params![state.map(JobState::as_str), limit as i64], from_row)?;
        rows.map(|r| checked(r?)).collect()
    }

    fn claim_next(&self, now_ms: i64) -> Result<Option<JobRecord>, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let id: Option<String> = tx
            .query_row(
                "SELECT id FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1",
                [],
                |r| r.get(0),
            )
            .optional()?;
        let Some(id) = id else { return Ok(None) };
        tx.execute(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_at_ms = ?2, \
             finished_at_ms = NULL, progress = 0, frames = 0, steps = 0, sim_time = 0, result_bytes = 0 \
             WHERE id = ?1",
            params![id, now_ms],
        )?;
        tx.execute("DELETE FROM frames WHERE job_id = ?1", [&id])?;
        let job = tx.query_row(
            &format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"),
            [&id],
            from_row,
        )?;
        tx.commit()?;
        checked(job).map(Some)
    }

    fn update_progress(&self, id: &str, p: &ProgressUpdate) -> Result<(), StoreError> {
        self.conn().execute(
            "UPDATE jobs SET progress = ?2, steps = ?3, frames = ?4, sim_time = ?5, result_bytes = ?6 \
             WHERE id = ?1 AND state = 'running'",
            params![id, p.progress, p.steps as i64, p.frames as i64, p.sim_time, p.result_bytes as i64],
        )?;
        Ok(())
    }

    fn finish(
        &self,
        id: &str,
        state: JobState,
        error: &str,
        now_ms: i64,
        p: &ProgressUpdate,
    ) -> Result<(), StoreError> {
        let finished = state.is_terminal().then_some(now_ms);
        self.conn().execute(
            "UPDATE jobs SET state = ?2, error = ?3, finished_at_ms = ?4, progress = ?5, steps = ?6, \
             frames = ?7, sim_time = ?8, result_bytes = ?9 WHERE id = ?1",
            params![
                id,
                state.as_str(),
                error,
                finished,
                p.progress,
                p.steps as i64,
                p.frames as i64,
                p.sim_time,
                p.result_bytes as i64
            ],
        )?;
        Ok(())
    }

    fn cancel_queued(&self, id: &str, now_ms: i64) -> Result<bool, StoreError> {
        let n = self.conn().execute(
            "UPDATE jobs SET state = 'cancelled', finished_at_ms = ?2 WHERE id = ?1 AND state = 'queued'",
            params![id, now_ms],
        )?;
        Ok(n == 1)
    }

    fn requeue_running(&self, note: &str) -> Result<Vec<String>, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let ids: Vec<String> = {
            let mut stmt =
                tx.prepare("SELECT id FROM jobs WHERE state = 'running' ORDER BY seq")?;
            let rows = stmt.query_map([], |r| r.get(0))?;
            rows.collect::<Result<_, _>>()?
        };
        tx.execute(
            "UPDATE jobs SET state = 'queued', error = ?1 || ' (attempt ' || attempts || ')' WHERE state = 'running'",
            [note],
        )?;
        tx.commit()?;
        Ok(ids)
    }

    fn add_frame(&self, id: &str, row: &FrameRow) -> Result<(), StoreError> {
        self.conn().execute(
            "INSERT OR REPLACE INTO frames (job_id, idx, t, diagnostics) VALUES (?1, ?2, ?3, ?4)",
            params![id, row.index as i64, row.t, row.diagnostics],
        )?;
        Ok(())
    }

    fn frames(&self, id: &str) -> Result<Vec<FrameRow>, StoreError> {
        let conn = self.conn();
        let mut stmt =
            conn.prepare("SELECT idx, t, diagnostics FROM frames WHERE job_id = ?1 ORDER BY idx")?;
        let rows = stmt.query_map([id], |r| {
            Ok(FrameRow {
                index: r.get::<_, i64>(0)? as u64,
                t: r.get(1)?,
                diagnostics: r.get(2)?,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    fn counts(&self) -> Result<Vec<(JobState, u64)>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT state, COUNT(*) FROM jobs GROUP BY state")?;
        let rows: Vec<(String, i64)> = stmt
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
            .collect::<Result<_, _>>()?;
        Ok(JobState::ALL
            .into_iter()
            .map(|s| {
                let n = rows
                    .iter()
                    .find(|(name, _)| name == s.as_str())
                    .map_or(0, |r| r.1);
                (s, n as u64)
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(id: &str) -> JobRecord {
        JobRecord {
            id: id.into(),
            state: JobState::Queued,
            progress: 0.0,
            error: String::new(),
            scene_toml: "name = \"x\"".into(),
            scene_name: "x".into(),
            solver: "advect2d".into(),
            submitted_at_ms: 1,
            started_at_ms: None,
            finished_at_ms: None,
            frames: 0,
            steps: 0,
            sim_time: 0.0,
            end_time: 1.0,
            attempts: 0,
            result_bytes: 0,
            estimate: Cost {
                particles: 10,
                steps: Some(5),
                wall_s: None,
                memory_bytes: 100,
            },
        }
    }

    #[test]
    fn jobs_move_through_their_life_and_survive_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("jobs.sqlite");
        {
            let store = SqliteStore::open(&path).unwrap();
            store.insert(&job("a")).unwrap();
            store.insert(&job("b")).unwrap();
            store.insert(&job("c")).unwrap();
            let a = store.claim_next(10).unwrap().unwrap();
            assert_eq!(
                (a.id.as_str(), a.state, a.attempts),
                ("a", JobState::Running, 1)
            );
            let p = ProgressUpdate {
                progress: 0.5,
                steps: 3,
                frames: 2,
                sim_time: 0.5,
                result_bytes: 100,
            };
            store.update_progress("a", &p).unwrap();
            store
                .add_frame(
                    "a",
                    &FrameRow {
                        index: 0,
                        t: 0.0,
                        diagnostics: "{}".into(),
                    },
                )
                .unwrap();
            assert!(store.cancel_queued("c", 11).unwrap());
            assert!(
                !store.cancel_queued("a", 11).unwrap(),
                "a running job is not cancelled here"
            );
            let b = store.claim_next(12).unwrap().unwrap();
            store
                .finish(&b.id, JobState::Succeeded, "", 13, &p)
                .unwrap();
            assert!(store.claim_next(14).unwrap().is_none());
        }
        // The server died while `a` ran.
        let store = SqliteStore::open(&path).unwrap();
        let a = store.get("a").unwrap().unwrap();
        assert_eq!(
            (a.state, a.steps, a.result_bytes),
            (JobState::Running, 3, 100)
        );
        assert_eq!(
            store.requeue_running("interrupted").unwrap(),
            vec!["a".to_string()]
        );
        let a = store.get("a").unwrap().unwrap();
        assert_eq!(a.state, JobState::Queued);
        assert_eq!(a.error, "interrupted (attempt 1)");
        let again = store.claim_next(20).unwrap().unwrap();
        assert_eq!(
            (again.id.as_str(), again.attempts, again.steps),
            ("a", 2, 0)
        );
        assert!(
            store.frames("a").unwrap().is_empty(),
            "a rerun starts with no frames"
        );
        let states: Vec<_> = store
            .list(None, 10)
            .unwrap()
            .iter()
            .map(|j| (j.id.clone(), j.state))
            .collect();
        assert_eq!(
            states,
            vec![
                ("c".into(), JobState::Cancelled),
                ("b".into(), JobState::Succeeded),
                ("a".into(), JobState::Running)
            ]
        );
        let counts = store.counts().unwrap();
        assert!(
            counts.contains(&(JobState::Succeeded, 1)) && counts.contains(&(JobState::Queued, 0))
        );
        assert!(store.get("zzz").unwrap().is_none());
    }
}
