//! Byte streams of job logs: a live job's MCAP log followed as it grows
//! (only committed bytes, which never change), a finished job's file read
//! whole. Chunks go through a bounded channel, so a slow reader holds at
//! most a few chunks in memory and never slows the solver: it reads the
//! file at its own pace.
use std::io::SeekFrom;
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncSeekExt};
use tokio::sync::mpsc;

use super::{JobError, JobState, Jobs};

/// Bytes per chunk of a stream.
pub const CHUNK_SIZE: usize = 256 * 1024;

/// A piece of a log: its offset in the file and the bytes.
#[derive(Debug, Clone)]
pub struct Chunk {
    /// Offset of `data` in the file.
    pub offset: u64,
    /// The bytes.
    pub data: Vec<u8>,
}

type Tx = mpsc::Sender<Result<Chunk, JobError>>;

/// Streams the log of job `id` from its first byte: live while the job
/// runs (ending when its log is closed), the whole file once it finished;
/// a queued job's stream waits for it to start.
pub fn stream_log(
    jobs: Arc<Jobs>,
    id: String,
) -> Result<mpsc::Receiver<Result<Chunk, JobError>>, JobError> {
    jobs.get(&id)?;
    let (tx, rx) = mpsc::channel(4);
    tokio::spawn(async move {
        if let Err(e) = follow(&jobs, &id, &tx).await {
            let _ = tx.send(Err(e)).await;
        }
    });
    Ok(rx)
}

/// Streams the finished result file of job `id`.
pub fn read_result(
    jobs: Arc<Jobs>,
    id: String,
) -> Result<mpsc::Receiver<Result<Chunk, JobError>>, JobError> {
    let job = jobs.get(&id)?;
    if !job.state.is_terminal() {
        return Err(JobError::NotReady(format!(
            "job {id} is {}; its result exists once it has finished (StreamFrames follows it live)",
            job.state.as_str()
        )));
    }
    let path = jobs.result_path(&id);
    if !path.exists() {
        return Err(JobError::NotFound(format!(
            "{id} (no result: it never started)"
        )));
    }
    let (tx, rx) = mpsc::channel(4);
    tokio::spawn(async move {
        let mut offset = 0;
        if let Err(e) = send_range(&path, &mut offset, None, &tx).await {
            let _ = tx.send(Err(e)).await;
        }
    });
    Ok(rx)
}

/// Sends the bytes of `path` from `*offset` up to `end` (or its end), and
/// advances `offset`. Returns early, without error, if the receiver left.
async fn send_range(
    path: &std::path::Path,
    offset: &mut u64,
    end: Option<u64>,
    tx: &Tx,
) -> Result<(), JobError> {
    let mut file = tokio::fs::File::open(path).await?;
    let end = match end {
        Some(e) => e,
        None => file.metadata().await?.len(),
    };
    file.seek(SeekFrom::Start(*offset)).await?;
    while *offset < end {
        let n = ((end - *offset) as usize).min(CHUNK_SIZE);
        let mut data = vec![0u8; n];
        file.read_exact(&mut data).await?;
        let chunk = Chunk {
            offset: *offset,
            data,
        };
        *offset += n as u64;
        if tx.send(Ok(chunk)).await.is_err() {
            return Ok(());
        }
    }
    Ok(())
}

async fn follow(jobs: &Jobs, id: &str, tx: &Tx) -> Result<(), JobError> {
    let mut events = jobs.subscribe();
    let path = jobs.result_path(id);
    loop {
        if let Some(mut committed) = jobs.follow(id) {
            let mut offset = 0;
            loop {
                let c = *committed.borrow_and_update();
                if c.bytes > offset {
                    send_range(&path, &mut offset, Some(c.bytes), tx).await?;
                    if tx.is_closed() {
                        return Ok(());
                    }
                }
                if c.done || committed.changed().await.is_err() {
                    // The writer closed the log: everything is committed.
                    let last = committed.borrow().bytes;
                    if last > offset {
                        send_range(&path, &mut offset, Some(last), tx).await?;
                    }
                    return Ok(());
                }
            }
        }
        let job = jobs.get(id)?;
        match job.state {
            state if state.is_terminal() => {
                if !path.exists() {
                    return Err(JobError::NoResult(id.to_string()));
                }
                let mut offset = 0;
                return send_range(&path, &mut offset, None, tx).await;
            }
            JobState::Queued => {
                // Wait for this job to change (or look again after a while).
                let wait = async {
                    loop {
                        match events.recv().await {
                            Ok(e) if e.job.id == id => return,
                            Ok(_) => continue,
                            Err(_) => return,
                        }
                    }
                };
                let _ = tokio::time::timeout(Duration::from_millis(500), wait).await;
                if tx.is_closed() {
                    return Ok(());
                }
            }
            // Claimed, and its log about to open.
            _ => tokio::time::sleep(Duration::from_millis(10)).await,
        }
    }
}
