#![allow(dead_code)]
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use partiflow::jobs::{Config, Jobs};
use partiflow::proto::v1::{self, simulation_service_client::SimulationServiceClient};
use tonic::transport::Channel;

pub type Client = SimulationServiceClient<Channel>;

/// An in-process server.
pub struct Server {
    pub grpc: SocketAddr,
    pub http: SocketAddr,
    pub jobs: Arc<Jobs>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
    workers: Vec<tokio::task::JoinHandle<()>>,
}

impl Server {
    pub async fn start(data_dir: &Path, workers: usize) -> Server {
        let mut config = Config::new(data_dir);
        config.workers = workers;
        Server::start_with(config).await
    }

    pub async fn start_with(config: Config) -> Server {
        let jobs = Jobs::open(&config).expect("open the data directory");
        let (g, h, bound) = partiflow::api::bind(
            "127.0.0.1:0".parse().unwrap(),
            "127.0.0.1:0".parse().unwrap(),
        )
        .await
        .expect("bind");
        let workers = jobs.spawn_workers();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let stopping = jobs.clone();
        let serving = jobs.clone();
        let task = tokio::spawn(async move {
            partiflow::api::serve(serving, g, h, async move {
                let _ = rx.await;
                stopping.shutdown();
            })
            .await
            .expect("serve");
        });
        Server {
            grpc: bound.grpc,
            http: bound.http,
            jobs,
            stop: Some(tx),
            task: Some(task),
            workers,
        }
    }

    pub async fn client(&self) -> Client {
        SimulationServiceClient::connect(format!("http://{}", self.grpc))
            .await
            .expect("connect")
    }

    /// Graceful stop: running jobs stop and are re-queued; waits for the workers.
    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.task.take().unwrap().await.unwrap();
        for w in self.workers.drain(..) {
            w.await.unwrap();
        }
    }
}

/// A scene text for advect2d.
pub fn advect_scene(
    name: &str,
    preset: &str,
    h: f64,
    end: f64,
    every: f64,
    extra_time: &str,
) -> String {
    format!(
        "name = \"{name}\"\nsolver = \"advect2d\"\npreset = \"{preset}\"\n[resolution]\nh = {h}\n\
         [time]\nend = {end}\n{extra_time}\n[output]\nevery = {every}\nfields = [\"id\", \"c\", \"u\", \"v\"]\nprecision = \"f64\"\n"
    )
}

/// A job that runs for a while (seconds) in the test profile.
pub fn slow_scene(name: &str) -> String {
    advect_scene(name, "single_vortex", 0.004, 8.0, 0.25, "lcfl = 0.03")
}

pub fn quick_scene(name: &str) -> String {
    advect_scene(name, "solid_rotation", 0.05, 0.5, 0.1, "")
}

pub async fn submit(client: &mut Client, scene: &str) -> v1::Job {
    client
        .submit_job(v1::SubmitJobRequest {
            scene_toml: scene.to_string(),
        })
        .await
        .expect("submit")
        .into_inner()
}

pub async fn get(client: &mut Client, id: &str) -> v1::Job {
    client
        .get_job(v1::GetJobRequest { id: id.to_string() })
        .await
        .expect("get")
        .into_inner()
}

/// Polls until `pred` holds for the job (or panics after `secs`).
pub async fn wait_for(
    client: &mut Client,
    id: &str,
    secs: u64,
    pred: impl Fn(&v1::Job) -> bool,
) -> v1::Job {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let job = get(client, id).await;
        if pred(&job) {
            return job;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting on job {id}: {job:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub fn is_terminal(j: &v1::Job) -> bool {
    [
        v1::JobState::Succeeded,
        v1::JobState::Failed,
        v1::JobState::Cancelled,
    ]
    .iter()
    .any(|s| *s as i32 == j.state)
}

pub async fn download(client: &mut Client, id: &str) -> Vec<u8> {
    let mut stream = client
        .download_result(v1::DownloadResultRequest { id: id.to_string() })
        .await
        .expect("download")
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(chunk) = stream.message().await.expect("chunk") {
        assert_eq!(chunk.offset, bytes.len() as u64);
        bytes.extend_from_slice(&chunk.data);
    }
    bytes
}

pub async fn stream_all(client: &mut Client, id: &str) -> Vec<u8> {
    let mut stream = client
        .stream_frames(v1::StreamFramesRequest { id: id.to_string() })
        .await
        .expect("stream")
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(chunk) = stream.message().await.expect("chunk") {
        assert_eq!(chunk.offset, bytes.len() as u64);
        bytes.extend_from_slice(&chunk.data);
    }
    bytes
}

/// A plain HTTP/1.1 GET: status, headers and body.
pub fn http_get(addr: SocketAddr, path: &str) -> (u16, String, Vec<u8>) {
    let mut s = TcpStream::connect(addr).expect("connect http");
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).expect("read http");
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("end of headers");
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status: u16 = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let mut body = raw[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        body = dechunk(&body);
    }
    (status, head, body)
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let eol = b.windows(2).position(|w| w == b"\r\n").unwrap();
        let n = usize::from_str_radix(std::str::from_utf8(&b[..eol]).unwrap().trim(), 16).unwrap();
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 2 + n + 2..];
    }
}
