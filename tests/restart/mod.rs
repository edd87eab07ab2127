use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

use partiflow::output::read_log;
use partiflow::proto::v1;

use crate::harness::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_keeps_every_job_and_result_and_reruns_the_interrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let quick = submit(&mut client, &quick_scene("kept")).await;
    let quick = wait_for(&mut client, &quick.id, 60, is_terminal).await;
    let result = download(&mut client, &quick.id).await;
    let slow = submit(&mut client, &slow_scene("interrupted")).await;
    wait_for(&mut client, &slow.id, 60, |j| j.frames >= 2).await;
    server.stop().await;

    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let again = get(&mut client, &quick.id).await;
    assert_eq!(again, quick, "a finished job is kept as it was");
    assert!(download(&mut client, &quick.id).await == result);
    let rerun = wait_for(&mut client, &slow.id, 120, is_terminal).await;
    assert_eq!(rerun.state, v1::JobState::Succeeded as i32, "{rerun:?}");
    assert_eq!(rerun.attempts, 2);
    let contents = read_log(&download(&mut client, &slow.id).await).unwrap();
    assert_eq!(contents.frames.len(), 33, "the rerun's log starts afresh");
    let list = client
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.jobs.len(), 2);
    server.stop().await;
}

/// The `partiflow serve` binary, with its bound addresses.
struct Process {
    child: Child,
    grpc: String,
}

fn spawn_server(dir: &std::path::Path) -> Process {
    let mut child = Command::new(env!("CARGO_BIN_EXE_partiflow"))
        .args([
            "serve",
            "--grpc",
            "127.0.0.1:0",
            "--http",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--data-dir",
        ])
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start partiflow serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let grpc = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("grpc="))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    Process { child, grpc }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_during_a_job_requeues_it_and_its_partial_log_is_readable() {
    let dir = tempfile::tempdir().unwrap();
    let mut first = spawn_server(dir.path());
    let mut client = v1::simulation_service_client::SimulationServiceClient::connect(format!(
        "http://{}",
        first.grpc
    ))
    .await
    .unwrap();
    let job = submit(&mut client, &slow_scene("killed")).await;
    let running = wait_for(&mut client, &job.id, 60, |j| j.frames >= 3).await;
    first.child.kill().unwrap(); // SIGKILL: no chance to close anything
    first.child.wait().unwrap();

    // The log is cut wherever the writer was, yet every complete frame reads.
    let bytes = std::fs::read(dir.path().join("results").join(format!("{}.mcap", job.id))).unwrap();
    let partial = read_log(&bytes).unwrap();
    assert!(!partial.complete);
    assert!(
        partial.frames.len() as u64 >= running.frames,
        "{} frames readable, {} reported written",
        partial.frames.len(),
        running.frames
    );

    let mut second = spawn_server(dir.path());
    let mut client = v1::simulation_service_client::SimulationServiceClient::connect(format!(
        "http://{}",
        second.grpc
    ))
    .await
    .unwrap();
    let rerun = wait_for(&mut client, &job.id, 180, is_terminal).await;
    assert_eq!(rerun.state, v1::JobState::Succeeded as i32, "{rerun:?}");
    assert_eq!(rerun.attempts, 2, "the interrupted job ran again");
    let contents = read_log(&download(&mut client, &job.id).await).unwrap();
    assert!(contents.complete);
    assert_eq!(contents.frames.len(), 33);
    second.child.kill().unwrap();
    second.child.wait().unwrap();
}
