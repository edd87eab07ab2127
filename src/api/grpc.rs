//! The gRPC `SimulationService` over the job service.
use std::pin::Pin;
use std::sync::Arc;

use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use crate::jobs::{self, EventKind, JobError, JobRecord, JobState, Jobs};
use crate::proto::v1::{
    self, simulation_service_server::SimulationService, CancelJobRequest, DataChunk,
    DownloadResultRequest, GetJobRequest, JobEventKind, ListJobsRequest, ListJobsResponse,
    StreamFramesRequest, SubmitJobRequest, WatchJobRequest,
};

/// The gRPC API handlers.
#[derive(Clone)]
pub struct Api {
    jobs: Arc<Jobs>,
}

impl Api {
    /// Handlers over `jobs`.
    pub fn new(jobs: Arc<Jobs>) -> Self {
        Api { jobs }
    }
}

fn timestamp(ms: Option<i64>) -> Option<prost_types::Timestamp> {
    ms.map(|ms| prost_types::Timestamp {
        seconds: ms.div_euclid(1000),
        nanos: (ms.rem_euclid(1000) * 1_000_000) as i32,
    })
}

/// The API's state enum for a stored state.
pub fn state_to_proto(s: JobState) -> v1::JobState {
    match s {
        JobState::Queued => v1::JobState::Queued,
        JobState::Running => v1::JobState::Running,
        JobState::Succeeded => v1::JobState::Succeeded,
        JobState::Failed => v1::JobState::Failed,
        JobState::Cancelled => v1::JobState::Cancelled,
    }
}

/// The API's view of a job.
pub fn job_to_proto(j: &JobRecord) -> v1::Job {
    v1::Job {
        id: j.id.clone(),
        state: state_to_proto(j.state) as i32,
        progress: j.progress,
        error: j.error.clone(),
        submitted_at: timestamp(Some(j.submitted_at_ms)),
        started_at: timestamp(j.started_at_ms),
        finished_at: timestamp(j.finished_at_ms),
        scene_name: j.scene_name.clone(),
        solver: j.solver.clone(),
        frames: j.frames,
        steps: j.steps,
        sim_time: j.sim_time,
        end_time: j.end_time,
        attempts: j.attempts,
        result_bytes: j.result_bytes,
        estimate: Some(v1::Estimate {
            particles: j.estimate.particles as u64,
            steps: j.estimate.steps,
            wall_s: j.estimate.wall_s,
            memory_bytes: j.estimate.memory_bytes,
        }),
    }
}

/// Maps service errors to gRPC statuses: bad scenes are `INVALID_ARGUMENT`
/// with every offending key, unknown jobs `NOT_FOUND`.
pub fn status(e: JobError) -> Status {
    match e {
        JobError::Scene(e) => Status::invalid_argument(e.to_string()),
        JobError::NotFound(_) | JobError::NoResult(_) => Status::not_found(e.to_string()),
        JobError::NotReady(m) => Status::failed_precondition(m),
        JobError::TooLarge(m) => Status::resource_exhausted(m),
        JobError::Store(e) => Status::internal(e.to_string()),
        JobError::Io(e) => Status::internal(format!("result file: {e}")),
    }
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<DataChunk, Status>> + Send>>;
type EventStream = Pin<Box<dyn Stream<Item = Result<v1::JobEvent, Status>> + Send>>;

fn chunks(rx: tokio::sync::mpsc::Receiver<Result<jobs::Chunk, JobError>>) -> ChunkStream {
    Box::pin(ReceiverStream::new(rx).map(|r| {
        r.map(|c| DataChunk {
            offset: c.offset,
            data: c.data,
        })
        .map_err(status)
    }))
}

/// Runs a store call off the async threads (SQLite blocks).
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, JobError> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(status)
}

#[tonic::async_trait]
impl SimulationService for Api {
    async fn submit_job(
        &self,
        request: Request<SubmitJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let jobs = self.jobs.clone();
        let text = request.into_inner().scene_toml;
        let job = blocking(move || jobs.submit(&text)).await?;
        Ok(Response::new(job_to_proto(&job)))
    }

    async fn get_job(&self, request: Request<GetJobRequest>) -> Result<Response<v1::Job>, Status> {
        let jobs = self.jobs.clone();
        let id = request.into_inner().id;
        let job = blocking(move || jobs.get(&id)).await?;
        Ok(Response::new(job_to_proto(&job)))
    }

    async fn list_jobs(
        &self,
        request: Request<ListJobsRequest>,
    ) -> Result<Response<ListJobsResponse>, Status> {
        let r = request.into_inner();
        let state = match v1::JobState::try_from(r.state) {
            Ok(v1::JobState::Unspecified) => None,
            Ok(s) => JobState::ALL
                .into_iter()
                .find(|st| state_to_proto(*st) == s),
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "state: unknown job state {}",
                    r.state
                )))
            }
        };
        let limit = if r.limit == 0 {
            100
        } else {
            r.limit.min(10_000)
        } as usize;
        let jobs = self.jobs.clone();
        let list = blocking(move || Ok(jobs.store().list(state, limit)?)).await?;
        Ok(Response::new(ListJobsResponse {
            jobs: list.iter().map(job_to_proto).collect(),
        }))
    }

    async fn cancel_job(
        &self,
        request: Request<CancelJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let jobs = self.jobs.clone();
        let id = request.into_inner().id;
        let job = blocking(move || jobs.cancel(&id)).await?;
        Ok(Response::new(job_to_proto(&job)))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        request: Request<WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = request.into_inner().id;
        // Subscribe before reading the snapshot so that no change is missed.
        let mut events = self.jobs.subscribe();
        let jobs = self.jobs.clone();
        let first = {
            let id = id.clone();
            blocking(move || jobs.get(&id)).await?
        };
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let jobs = self.jobs.clone();
        tokio::spawn(async move {
            let done = first.state.is_terminal();
            let snapshot = v1::JobEvent {
                kind: JobEventKind::Snapshot as i32,
                job: Some(job_to_proto(&first)),
            };
            if tx.send(Ok(snapshot)).await.is_err() || done {
                return;
            }
            loop {
                let event = match events.recv().await {
                    Ok(e) if e.job.id == id => e,
                    Ok(_) => continue,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                        // Missed events: send the job as it is now.
                        match jobs.get(&id) {
                            Ok(job) => jobs::JobEvent {
                                kind: EventKind::StateChanged,
                                job,
                            },
                            Err(e) => {
                                let _ = tx.send(Err(status(e))).await;
                                return;
                            }
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                };
                let kind = match event.kind {
                    EventKind::StateChanged => JobEventKind::StateChanged,
                    EventKind::Progress => JobEventKind::Progress,
                    EventKind::FrameWritten => JobEventKind::FrameWritten,
                };
                let terminal = event.job.state.is_terminal();
                let message = v1::JobEvent {
                    kind: kind as i32,
                    job: Some(job_to_proto(&event.job)),
                };
                if tx.send(Ok(message)).await.is_err() || terminal {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type StreamFramesStream = ChunkStream;

    async fn stream_frames(
        &self,
        request: Request<StreamFramesRequest>,
    ) -> Result<Response<Self::StreamFramesStream>, Status> {
        let id = request.into_inner().id;
        let rx = jobs::stream_log(self.jobs.clone(), id).map_err(status)?;
        Ok(Response::new(chunks(rx)))
    }

    type DownloadResultStream = ChunkStream;

    async fn download_result(
        &self,
        request: Request<DownloadResultRequest>,
    ) -> Result<Response<Self::DownloadResultStream>, Status> {
        let id = request.into_inner().id;
        let rx = jobs::read_result(self.jobs.clone(), id).map_err(status)?;
        Ok(Response::new(chunks(rx)))
    }
}
