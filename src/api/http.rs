//! The HTTP side: the dashboard, JSON routes, result downloads, health and
//! Prometheus metrics.
use std::fmt::Write as _;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;

use crate::jobs::{FrameRow, JobError, JobRecord, JobState, Jobs};

/// The HTTP routes over `jobs`.
pub fn router(jobs: Arc<Jobs>) -> Router {
    Router::new()
        .route("/", get(dashboard))
        .route("/jobs/{id}", get(job_page))
        .route("/api/jobs", get(list_jobs))
        .route("/api/jobs/{id}", get(get_job))
        .route("/api/jobs/{id}/frames", get(job_frames))
        .route("/api/jobs/{id}/result.mcap", get(result))
        .route("/bench", get(bench_page))
        .route("/bench/{file}", get(bench_file))
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/metrics", get(metrics))
        .with_state(jobs)
}

/// A job as JSON.
#[derive(Debug, Serialize)]
pub struct JobView {
    id: String,
    state: &'static str,
    progress: f64,
    error: String,
    scene_name: String,
    solver: String,
    submitted_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
    frames: u64,
    steps: u64,
    sim_time: f64,
    end_time: f64,
    attempts: u32,
    result_bytes: u64,
    result_url: Option<String>,
    estimate: EstimateView,
}

/// A job's estimate as JSON.
#[derive(Debug, Serialize)]
pub struct EstimateView {
    particles: usize,
    steps: Option<u64>,
    wall_s: Option<f64>,
    memory_bytes: u64,
}

fn rfc3339(ms: i64) -> String {
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms.max(0) as u64);
    humantime::format_rfc3339_seconds(t).to_string()
}

impl From<&JobRecord> for JobView {
    fn from(j: &JobRecord) -> Self {
        JobView {
            id: j.id.clone(),
            state: j.state.as_str(),
            progress: j.progress,
            error: j.error.clone(),
            scene_name: j.scene_name.clone(),
            solver: j.solver.clone(),
            submitted_at: rfc3339(j.submitted_at_ms),
            started_at: j.started_at_ms.map(rfc3339),
            finished_at: j.finished_at_ms.map(rfc3339),
            frames: j.frames,
            steps: j.steps,
            sim_time: j.sim_time,
            end_time: j.end_time,
            attempts: j.attempts,
            result_bytes: j.result_bytes,
            result_url: (j.state.is_terminal() && j.result_bytes > 0)
                .then(|| format!("/api/jobs/{}/result.mcap", j.id)),
            estimate: EstimateView {
                particles: j.estimate.particles,
                steps: j.estimate.steps,
                wall_s: j.estimate.wall_s,
                memory_bytes: j.estimate.memory_bytes,
            },
        }
    }
}

/// An error as an HTTP response.
struct HttpError(StatusCode, String);

impl From<JobError> for HttpError {
    fn from(e: JobError) -> Self {
        let code = match &e {
            JobError::Scene(_) => StatusCode::BAD_REQUEST,
            JobError::NotFound(_) | JobError::NoResult(_) => StatusCode::NOT_FOUND,
            JobError::NotReady(_) => StatusCode::CONFLICT,
            JobError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            JobError::Store(_) | JobError::Io(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        HttpError(code, e.to_string())
    }
}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        (self.0, Json(serde_json::json!({ "error": self.1 }))).into_response()
    }
}

/// Runs a store call off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, JobError> + Send + 'static,
) -> Result<T, HttpError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| HttpError(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .map_err(HttpError::from)
}

async fn list_jobs(State(jobs): State<Arc<Jobs>>) -> Result<Json<Vec<JobView>>, HttpError> {
    let list = blocking(move || Ok(jobs.store().list(None, 1000)?)).await?;
    Ok(Json(list.iter().map(JobView::from).collect()))
}

async fn get_job(
    State(jobs): State<Arc<Jobs>>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, HttpError> {
    let job = blocking(move || jobs.get(&id)).await?;
    Ok(Json(JobView::from(&job)))
}

async fn job_frames(
    State(jobs): State<Arc<Jobs>>,
    Path(id): Path<String>,
) -> Result<Json<Vec<serde_json::Value>>, HttpError> {
    let rows = blocking(move || {
        jobs.get(&id)?;
        Ok(jobs.store().frames(&id)?)
    })
    .await?;
    Ok(Json(
        rows.iter()
            .map(|r| serde_json::from_str(&r.diagnostics).unwrap_or(serde_json::Value::Null))
            .collect(),
    ))
}

async fn result(
    State(jobs): State<Arc<Jobs>>,
    Path(id): Path<String>,
) -> Result<Response, HttpError> {
    let job = {
        let jobs = jobs.clone();
        let id = id.clone();
        blocking(move || jobs.get(&id)).await?
    };
    if !job.state.is_terminal() {
        return Err(HttpError(
            StatusCode::CONFLICT,
            format!(
                "job {id} is {}; download it once it has finished",
                job.state.as_str()
            ),
        ));
    }
    let path = jobs.result_path(&id);
    let file = tokio::fs::File::open(&path).await.map_err(|_| {
        HttpError(
            StatusCode::NOT_FOUND,
            format!("job {id} has no result (it never started)"),
        )
    })?;
    let len = file.metadata().await.map(|m| m.len()).unwrap_or(0);
    let body = Body::from_stream(tokio_util::io::ReaderStream::with_capacity(
        file,
        256 * 1024,
    ));
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{id}.mcap\""),
            ),
        ],
        body,
    )
        .into_response())
}

/// The charts of the latest `partiflow bench` run written to `DATA_DIR/bench`.
async fn bench_page(State(jobs): State<Arc<Jobs>>) -> Html<String> {
    let dir = jobs.data_dir().join("bench");
    let mut charts: Vec<String> = std::fs::read_dir(&dir)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok()?.file_name().into_string().ok())
                .filter(|n| n.ends_with(".svg"))
                .collect()
        })
        .unwrap_or_default();
    charts.sort();
    let mut b = String::from(
        "<p><a href=\"/\">&larr; all jobs</a></p><h1>Speed against accuracy, and stability</h1>",
    );
    if charts.is_empty() {
        let _ = write!(
            b,
            "<p>No results yet. Run <code>partiflow bench accuracy --out {0}</code> and \
             <code>partiflow bench stability --out {0}</code>.</p>",
            esc(&dir.display().to_string())
        );
    }
    for c in &charts {
        let _ = write!(
            b,
            "<img src=\"/bench/{0}\" alt=\"{0}\" style=\"max-width:48%;margin:4px\">",
            esc(c)
        );
    }
    for data in ["results.csv", "stability.csv"] {
        if dir.join(data).exists() {
            let _ = write!(b, "<p><a href=\"/bench/{data}\">{data}</a></p>");
        }
    }
    page("partiflow bench", false, &b)
}

/// A file of the bench directory (charts and tables only, no paths).
async fn bench_file(
    State(jobs): State<Arc<Jobs>>,
    Path(file): Path<String>,
) -> Result<Response, HttpError> {
    let kind = match file.rsplit_once('.').map(|(_, ext)| ext) {
        Some("svg") => "image/svg+xml",
        Some("png") => "image/png",
        Some("csv") => "text/csv",
        Some("json") => "application/json",
        _ => {
            return Err(HttpError(
                StatusCode::NOT_FOUND,
                format!("no bench file {file}"),
            ))
        }
    };
    if !file
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || "._-".contains(c))
        || file.starts_with('.')
    {
        return Err(HttpError(
            StatusCode::NOT_FOUND,
            format!("no bench file {file}"),
        ));
    }
    let bytes = tokio::fs::read(jobs.data_dir().join("bench").join(&file))
        .await
        .map_err(|_| HttpError(StatusCode::NOT_FOUND, format!("no bench file {file}")))?;
    Ok(([(header::CONTENT_TYPE, kind)], bytes).into_response())
}

async fn metrics(State(jobs): State<Arc<Jobs>>) -> Result<Response, HttpError> {
    let counts = {
        let jobs = jobs.clone();
        blocking(move || Ok(jobs.store().counts()?)).await?
    };
    let mut out = String::new();
    out.push_str(
        "# HELP partiflow_jobs Jobs in the store by state.\n# TYPE partiflow_jobs gauge\n",
    );
    for (state, n) in &counts {
        let _ = writeln!(out, "partiflow_jobs{{state=\"{}\"}} {n}", state.as_str());
    }
    let queued = counts
        .iter()
        .find(|(s, _)| *s == JobState::Queued)
        .map_or(0, |c| c.1);
    let _ = write!(
        out,
        "# HELP partiflow_queue_length Jobs waiting for a worker.\n# TYPE partiflow_queue_length gauge\n\
         partiflow_queue_length {queued}\n\
         # HELP partiflow_jobs_running Jobs running now.\n# TYPE partiflow_jobs_running gauge\n\
         partiflow_jobs_running {}\n\
         # HELP partiflow_workers Size of the worker pool.\n# TYPE partiflow_workers gauge\n\
         partiflow_workers {}\n\
         # HELP partiflow_frames_written_total Frames written since the server started.\n\
         # TYPE partiflow_frames_written_total counter\n\
         partiflow_frames_written_total {}\n",
        jobs.running(),
        jobs.workers(),
        jobs.frames_written()
    );
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response())
}

/// Escapes text for HTML.
pub(crate) fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

const STYLE: &str = "<style>body{font-family:system-ui,sans-serif;margin:2em;color:#222}\
table{border-collapse:collapse;font-size:14px}td,th{padding:4px 10px;border-bottom:1px solid #ddd;text-align:left}\
th{background:#f4f4f4}.bar{width:120px;height:10px;background:#eee;display:inline-block}\
.bar i{display:block;height:10px;background:#3a7}.failed{color:#b22}.succeeded{color:#272}\
.running{color:#16a}.charts svg{margin:4px;border:1px solid #eee}.cancelled{color:#888}pre{background:#f7f7f7;padding:1em}</style>";

fn page(title: &str, refresh: bool, body: &str) -> Html<String> {
    let meta = if refresh {
        "<meta http-equiv=\"refresh\" content=\"2\">"
    } else {
        ""
    };
    Html(format!(
        "<!doctype html><html><head><meta charset=\"utf-8\">{meta}<title>{}</title>{STYLE}</head><body>{body}</body></html>",
        esc(title)
    ))
}

fn time_cell(ms: Option<i64>) -> String {
    ms.map(rfc3339).unwrap_or_else(|| "&ndash;".into())
}

async fn dashboard(State(jobs): State<Arc<Jobs>>) -> Result<Html<String>, HttpError> {
    let list = {
        let jobs = jobs.clone();
        blocking(move || Ok(jobs.store().list(None, 200)?)).await?
    };
    let mut b = String::from("<h1>partiflow</h1>");
    let _ = write!(
        b,
        "<p>{} jobs shown &middot; {} running on {} workers &middot; <a href=\"/bench\">speed and accuracy</a> &middot; <a href=\"/metrics\">metrics</a></p>",
        list.len(),
        jobs.running(),
        jobs.workers()
    );
    b.push_str(
        "<table><tr><th>job</th><th>scene</th><th>solver</th><th>state</th><th>progress</th>\
         <th>submitted</th><th>started</th><th>finished</th><th>frames</th><th>result</th></tr>",
    );
    for j in &list {
        let download = if j.state.is_terminal() && j.result_bytes > 0 {
            format!(
                "<a href=\"/api/jobs/{0}/result.mcap\">{1:.1} MB</a>",
                j.id,
                j.result_bytes as f64 / 1e6
            )
        } else {
            "&ndash;".into()
        };
        let _ = write!(
            b,
            "<tr><td><a href=\"/jobs/{id}\">{short}</a></td><td>{name}</td><td>{solver}</td>\
             <td class=\"{state}\" title=\"{err}\">{state}</td><td><span class=\"bar\"><i style=\"width:{pct:.0}%\"></i></span> {pct:.0}%</td>\
             <td>{sub}</td><td>{start}</td><td>{fin}</td><td>{frames}</td><td>{download}</td></tr>",
            id = j.id,
            short = &j.id[j.id.len().saturating_sub(12)..],
            name = esc(&j.scene_name),
            solver = esc(&j.solver),
            state = j.state.as_str(),
            err = esc(&j.error),
            pct = 100.0 * j.progress,
            sub = time_cell(Some(j.submitted_at_ms)),
            start = time_cell(j.started_at_ms),
            fin = time_cell(j.finished_at_ms),
            frames = j.frames,
        );
    }
    b.push_str("</table>");
    let active = list.iter().any(|j| !j.state.is_terminal());
    Ok(page("partiflow", active, &b))
}

/// The diagnostics of every frame as an HTML table (columns in first-seen order).
fn diagnostics_table(rows: &[FrameRow]) -> String {
    let parsed: Vec<serde_json::Map<String, serde_json::Value>> = rows
        .iter()
        .filter_map(|r| serde_json::from_str(&r.diagnostics).ok())
        .collect();
    let mut columns: Vec<String> = Vec::new();
    for row in &parsed {
        for k in row.keys() {
            if !columns.contains(k) {
                columns.push(k.clone());
            }
        }
    }
    let mut b = String::from("<table><tr>");
    for c in &columns {
        let _ = write!(b, "<th>{}</th>", esc(c));
    }
    b.push_str("</tr>");
    for row in &parsed {
        b.push_str("<tr>");
        for c in &columns {
            let cell = match row.get(c) {
                Some(serde_json::Value::Number(n)) => match n.as_f64() {
                    Some(x) if n.is_f64() => format!("{x:.6e}"),
                    _ => n.to_string(),
                },
                Some(serde_json::Value::String(s)) => esc(s),
                Some(serde_json::Value::Null) => "NaN".into(),
                Some(other) => esc(&other.to_string()),
                None => String::new(),
            };
            let _ = write!(b, "<td>{cell}</td>");
        }
        b.push_str("</tr>");
    }
    b.push_str("</table>");
    b
}

async fn job_page(
    State(jobs): State<Arc<Jobs>>,
    Path(id): Path<String>,
) -> Result<Html<String>, HttpError> {
    let (job, rows) = blocking(move || {
        let job = jobs.get(&id)?;
        let rows = jobs.store().frames(&id)?;
        Ok((job, rows))
    })
    .await?;
    let mut b = format!(
        "<p><a href=\"/\">&larr; all jobs</a></p><h1>{}</h1><table>",
        esc(&job.scene_name)
    );
    let view = JobView::from(&job);
    let fields = [
        ("id", job.id.clone()),
        ("solver", esc(&job.solver)),
        (
            "state",
            format!("<span class=\"{0}\">{0}</span>", job.state.as_str()),
        ),
        (
            "progress",
            format!(
                "{:.1}% (t = {:.6} of {})",
                100.0 * job.progress,
                job.sim_time,
                job.end_time
            ),
        ),
        ("steps", job.steps.to_string()),
        ("frames", job.frames.to_string()),
        ("attempts", job.attempts.to_string()),
        ("submitted", view.submitted_at.clone()),
        ("started", view.started_at.clone().unwrap_or_default()),
        ("finished", view.finished_at.clone().unwrap_or_default()),
        ("error", esc(&job.error)),
    ];
    for (k, v) in fields {
        let _ = write!(b, "<tr><th>{k}</th><td>{v}</td></tr>");
    }
    b.push_str("</table>");
    if let Some(url) = &view.result_url {
        let _ = write!(
            b,
            "<p><a href=\"{url}\">download result.mcap</a> ({} bytes)</p>",
            job.result_bytes
        );
    }
    b.push_str("<h2>Diagnostics</h2><div class=\"charts\">");
    b.push_str(&super::svg::diagnostics_charts(&rows));
    b.push_str("</div>");
    b.push_str(&diagnostics_table(&rows));
    let _ = write!(b, "<h2>Scene</h2><pre>{}</pre>", esc(&job.scene_toml));
    Ok(page(&job.scene_name, !job.state.is_terminal(), &b))
}
