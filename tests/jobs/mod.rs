use std::time::Duration;

use partiflow::output::read_log;
use partiflow::proto::v1;

use crate::harness::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submitted_job_streams_live_and_every_copy_of_the_result_is_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let job = submit(&mut client, &slow_scene("live")).await;
    assert_eq!(job.state, v1::JobState::Queued as i32);
    assert_eq!(job.scene_name, "live");

    // Follow the stream from the start, noting what arrived while the job ran.
    let mut stream = client
        .stream_frames(v1::StreamFramesRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut streamed = Vec::new();
    let mut frames_seen_while_running = 0;
    while let Some(chunk) = stream.message().await.unwrap() {
        assert_eq!(chunk.offset, streamed.len() as u64);
        streamed.extend_from_slice(&chunk.data);
        let now = get(&mut client, &job.id).await;
        if now.state == v1::JobState::Running as i32 {
            // What arrived so far is a readable log, frame by frame.
            let partial = read_log(&streamed).expect("a live prefix decodes");
            assert!(!partial.complete);
            frames_seen_while_running = frames_seen_while_running.max(partial.frames.len());
        }
    }
    assert!(
        frames_seen_while_running >= 2,
        "frames must arrive while the job runs; saw {frames_seen_while_running}"
    );
    let done = wait_for(&mut client, &job.id, 120, is_terminal).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{done:?}");
    assert_eq!(done.progress, 1.0);
    assert_eq!(done.frames, 33);
    assert_eq!(done.result_bytes, streamed.len() as u64);

    let downloaded = download(&mut client, &job.id).await;
    let (status, _, over_http) =
        http_get(server.http, &format!("/api/jobs/{}/result.mcap", job.id));
    assert_eq!(status, 200);
    assert!(downloaded == streamed, "download differs from the stream");
    assert!(
        over_http == streamed,
        "HTTP download differs from the stream"
    );
    // A late subscriber gets the whole stream from the first byte.
    assert!(stream_all(&mut client, &job.id).await == streamed);

    // Decode with the mcap crate's indexed reader too: the summary is there.
    let summary = mcap::Summary::read(&downloaded).unwrap().expect("summary");
    assert_eq!(summary.stats.unwrap().message_count, 66);
    let contents = read_log(&downloaded).unwrap();
    assert!(contents.complete);
    assert_eq!(contents.frames.len(), 33);
    assert_eq!(contents.metadata["scene"]["toml"], slow_scene("live"));
    let first = &contents.frames[0];
    let last = contents.frames.last().unwrap();
    assert_eq!(last.t, 8.0);
    let names: Vec<&str> = first.fields.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["x", "y", "z", "id", "c", "u", "v"]);
    // Every particle is back at its start at t = T.
    let err = (0..first.field("x").unwrap().len())
        .map(|i| {
            let dx = last.field("x").unwrap()[i] - first.field("x").unwrap()[i];
            let dy = last.field("y").unwrap()[i] - first.field("y").unwrap()[i];
            dx.hypot(dy)
        })
        .fold(0.0, f64::max);
    assert!(err < 1e-5, "largest return error {err:e}");
    assert!(
        contents.diagnostics.last().unwrap()["error_max"]
            .as_f64()
            .unwrap()
            < 1e-5
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_starts_with_a_snapshot_and_ends_at_the_final_state() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    // Queue the watched job behind a blocker so that the watch starts before it runs.
    let blocker = submit(&mut client, &slow_scene("blocker")).await;
    let job = submit(&mut client, &quick_scene("watched")).await;
    let mut events = client
        .watch_job(v1::WatchJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    client
        .cancel_job(v1::CancelJobRequest { id: blocker.id })
        .await
        .unwrap();
    let mut kinds = Vec::new();
    let mut last = None;
    while let Some(e) = events.message().await.unwrap() {
        kinds.push(e.kind);
        last = e.job;
    }
    assert_eq!(kinds[0], v1::JobEventKind::Snapshot as i32);
    assert!(
        kinds.contains(&(v1::JobEventKind::StateChanged as i32)),
        "{kinds:?}"
    );
    assert!(
        kinds.contains(&(v1::JobEventKind::FrameWritten as i32)),
        "{kinds:?}"
    );
    let last = last.unwrap();
    assert_eq!(last.state, v1::JobState::Succeeded as i32);
    assert_eq!(last.frames, 6);
    // Watching a finished job gives its snapshot and ends.
    let mut events = client
        .watch_job(v1::WatchJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let only = events.message().await.unwrap().unwrap();
    assert_eq!(only.job.unwrap().state, v1::JobState::Succeeded as i32);
    assert!(events.message().await.unwrap().is_none());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_mid_run_leaves_a_complete_readable_partial_log() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let job = submit(&mut client, &slow_scene("cancelled")).await;
    // A second job waits in the queue behind it; cancel that one first.
    let queued = submit(&mut client, &slow_scene("never runs")).await;
    wait_for(&mut client, &job.id, 60, |j| j.frames >= 2).await;
    let q = client
        .cancel_job(v1::CancelJobRequest {
            id: queued.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(q.state, v1::JobState::Cancelled as i32);
    let status = client
        .download_result(v1::DownloadResultRequest {
            id: queued.id.clone(),
        })
        .await
        .expect_err("a job cancelled before it started has no result");
    assert_eq!(status.code(), tonic::Code::NotFound);

    client
        .cancel_job(v1::CancelJobRequest { id: job.id.clone() })
        .await
        .unwrap();
    let done = wait_for(&mut client, &job.id, 60, is_terminal).await;
    assert_eq!(done.state, v1::JobState::Cancelled as i32);
    let bytes = download(&mut client, &job.id).await;
    let contents = read_log(&bytes).unwrap();
    assert!(
        contents.complete,
        "a cancelled job's log is closed with its summary"
    );
    assert!(mcap::Summary::read(&bytes).unwrap().is_some());
    assert!(
        contents.frames.len() >= 2 && contents.frames.len() < 33,
        "{}",
        contents.frames.len()
    );
    assert_eq!(contents.frames.len() as u64, done.frames);
    // Cancelling again changes nothing.
    let again = client
        .cancel_job(v1::CancelJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.state, v1::JobState::Cancelled as i32);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_scenes_are_invalid_argument_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let good = quick_scene("bad");
    let cases = [
        (
            good.replace("[output]", "[output]\nbogus_key = 1"),
            "output.bogus_key: unknown key",
        ),
        (
            good.replace("end = 0.5", "end = -1"),
            "time.end: must be >= 0, got -1",
        ),
        (
            good.replace("h = 0.05", "h = 0"),
            "resolution.h: must be > 0",
        ),
        (
            good.replace("solid_rotation", "spiral"),
            "preset: unknown preset \"spiral\"",
        ),
        (
            good.replace("\"v\"]", "\"rho\"]"),
            "output.fields[3]: unknown field \"rho\"",
        ),
        (
            format!("{good}\n[params]\nperiod = \"fast\""),
            "params.period: expected a number, got a string",
        ),
        ("name = ".to_string(), "invalid TOML"),
    ];
    for (scene, expected) in cases {
        let status = client
            .submit_job(v1::SubmitJobRequest { scene_toml: scene })
            .await
            .expect_err("rejected");
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(
            status.message().contains(expected),
            "{:?} lacks {expected:?}",
            status.message()
        );
    }
    // Nothing was stored.
    let list = client
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(list.jobs.is_empty());
    // Unknown ids are NOT_FOUND everywhere.
    let id = "0123456789abcdef".to_string();
    let e = client
        .get_job(v1::GetJobRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let e = client
        .cancel_job(v1::CancelJobRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let e = client
        .watch_job(v1::WatchJobRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let e = client
        .stream_frames(v1::StreamFramesRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let e = client
        .download_result(v1::DownloadResultRequest { id })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reader_that_stops_reading_does_not_hold_up_the_job() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let job = submit(&mut client, &slow_scene("slow reader")).await;
    // Open the stream and read one chunk only.
    let mut stalled = client
        .stream_frames(v1::StreamFramesRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let first = stalled.message().await.unwrap().unwrap();
    assert_eq!(first.offset, 0);
    let done = wait_for(&mut client, &job.id, 120, is_terminal).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32);
    assert!(
        done.result_bytes > 4 * partiflow::jobs::CHUNK_SIZE as u64,
        "the log outgrows the stream's buffer"
    );
    // The stalled reader resumes and still gets every byte, in order.
    let mut bytes = first.data;
    while let Some(chunk) = stalled.message().await.unwrap() {
        assert_eq!(chunk.offset, bytes.len() as u64);
        bytes.extend_from_slice(&chunk.data);
    }
    assert!(bytes == download(&mut client, &job.id).await);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_blow_up_fails_the_job_with_the_diagnosis_and_keeps_its_frames() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    // dt 0.4 on a rotation of period 1: lcfl = 2.5, past every explicit scheme's limit.
    let scene = advect_scene(
        "too big a step",
        "solid_rotation",
        0.05,
        2.0,
        1.0,
        "dt = 0.4",
    );
    let job = submit(&mut client, &scene).await;
    let done = wait_for(&mut client, &job.id, 60, is_terminal).await;
    assert_eq!(done.state, v1::JobState::Failed as i32);
    assert!(
        done.error
            .contains("unstable: lcfl: lcfl 2.513 > 2 at t = 0.4"),
        "{}",
        done.error
    );
    assert!(done.error.contains("at step 1"), "{}", done.error);
    let contents = read_log(&download(&mut client, &job.id).await).unwrap();
    assert!(contents.complete);
    assert_eq!(
        contents.frames.len(),
        2,
        "initial frame and the failing state"
    );
    let last = contents.diagnostics.last().unwrap();
    assert!(
        last["failure"].as_str().unwrap().starts_with("lcfl"),
        "{last}"
    );
    server.stop().await;
    let _ = Duration::ZERO;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_scenes_are_refused_before_they_allocate() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = partiflow::jobs::Config::new(dir.path());
    config.max_particles = 5_000;
    config.max_memory = 1 << 19;
    let server = Server::start_with(config).await;
    let mut client = server.client().await;
    // 10^4 particles against a limit of 5000.
    let big = advect_scene("big", "single_vortex", 0.01, 1.0, 1.0, "");
    let status = client
        .submit_job(v1::SubmitJobRequest { scene_toml: big })
        .await
        .expect_err("refused");
    assert_eq!(status.code(), tonic::Code::ResourceExhausted);
    assert!(
        status.message().contains("10000 particles")
            && status.message().contains("--max-particles"),
        "{}",
        status.message()
    );
    // 4900 particles fit the count, not the 512 KiB memory limit.
    let heavy = advect_scene("heavy", "single_vortex", 1.0 / 70.0, 1.0, 1.0, "");
    let status = client
        .submit_job(v1::SubmitJobRequest { scene_toml: heavy })
        .await
        .expect_err("refused");
    assert_eq!(status.code(), tonic::Code::ResourceExhausted);
    assert!(
        status.message().contains("--max-memory"),
        "{}",
        status.message()
    );
    // A small one is accepted, with its estimate.
    let job = submit(&mut client, &quick_scene("small")).await;
    let e = job.estimate.unwrap();
    assert_eq!(e.particles, 400);
    // 0.5 of simulated time at lcfl 0.03 on omega = 2 pi, plus one step per frame.
    assert_eq!(
        e.steps,
        Some((0.5 * 2.0 * std::f64::consts::PI / 0.03).ceil() as u64 + 6)
    );
    assert!(e.wall_s.unwrap() > 0.0 && e.memory_bytes > 400 * 8);
    let listed = client
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.jobs.len(), 1, "refused scenes are not stored");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_solver_family_runs_through_the_server() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let lamb = std::fs::read_to_string("scenes/lamb_oseen.toml")
        .unwrap()
        .replace("end = 4.0", "end = 1.0");
    let zalesak = std::fs::read_to_string("scenes/zalesak_disk.toml")
        .unwrap()
        .replace("h = 0.01", "h = 0.04")
        .replace("end = 1.0", "end = 0.25");
    let dam = std::fs::read_to_string("scenes/dam_break_2d.toml")
        .unwrap()
        .replace("h = 0.04", "h = 0.1")
        .replace("end = 1.2", "end = 0.1");
    let sod = std::fs::read_to_string("scenes/sod_shock_tube.toml")
        .unwrap()
        .replace("h = 0.00078125", "h = 0.003125")
        .replace("end = 0.2", "end = 0.02");
    for (scene, grid, key) in [
        (lamb, Some("omega"), "error_l2"),
        (zalesak, Some("phi"), "area_change"),
        (dam, None, "front"),
        (sod, None, "mass"),
    ] {
        let job = submit(&mut client, &scene).await;
        let done = wait_for(&mut client, &job.id, 120, is_terminal).await;
        assert_eq!(
            done.state,
            v1::JobState::Succeeded as i32,
            "{} failed: {}",
            done.solver,
            done.error
        );
        let contents = read_log(&download(&mut client, &job.id).await).unwrap();
        assert!(
            contents.complete && contents.frames.len() >= 2,
            "{}",
            done.solver
        );
        let last = contents.diagnostics.last().unwrap();
        assert!(
            last[key].as_f64().is_some(),
            "{}: no {key} in {last}",
            done.solver
        );
        if let Some(name) = grid {
            let g = contents
                .grids
                .last()
                .unwrap_or_else(|| panic!("{}: no /grid/{name}", done.solver));
            assert_eq!(g.name, name);
            assert_eq!(g.values.len(), g.nx * g.ny);
        }
        if done.solver == "vortex2d" {
            let e = last["error_l2"].as_f64().unwrap();
            assert!(e < 0.02, "Lamb-Oseen error_l2 {e} at h = 0.125");
        }
    }
    server.stop().await;
}
