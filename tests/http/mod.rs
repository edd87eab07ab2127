use partiflow::proto::v1;

use crate::harness::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_json_health_and_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let mut client = server.client().await;
    let job = submit(&mut client, &quick_scene("<dashboard & co>")).await;
    let job = wait_for(&mut client, &job.id, 60, is_terminal).await;
    assert_eq!(job.state, v1::JobState::Succeeded as i32);

    let (status, _, body) = http_get(server.http, "/healthz");
    assert_eq!((status, body.as_slice()), (200, &b"ok\n"[..]));

    let (status, _, body) = http_get(server.http, "/");
    let html = String::from_utf8(body).unwrap();
    assert_eq!(status, 200);
    assert!(
        html.contains(&format!("/jobs/{}", job.id)),
        "the dashboard links the job"
    );
    assert!(
        html.contains("&lt;dashboard &amp; co&gt;"),
        "names are escaped"
    );
    assert!(html.contains(&format!("/api/jobs/{}/result.mcap", job.id)));

    let (status, _, body) = http_get(server.http, &format!("/jobs/{}", job.id));
    let html = String::from_utf8(body).unwrap();
    assert_eq!(status, 200);
    assert!(
        html.contains("<th>error_l2</th>"),
        "diagnostics table: {html}"
    );
    assert_eq!(html.matches("<tr><td>").count(), 6, "one row per frame");

    let (status, _, body) = http_get(server.http, "/api/jobs");
    assert_eq!(status, 200);
    let list: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(list[0]["id"], job.id.as_str());
    assert_eq!(list[0]["state"], "succeeded");

    let (status, _, body) = http_get(server.http, &format!("/api/jobs/{}", job.id));
    assert_eq!(status, 200);
    let one: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(one["frames"], 6);
    let (status, _, body) = http_get(server.http, &format!("/api/jobs/{}/frames", job.id));
    assert_eq!(status, 200);
    let frames: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(frames.as_array().unwrap().len(), 6);
    assert!(frames[5]["error_l2"].as_f64().unwrap() < 1e-5);

    // The bench page: empty, then with the charts of a run.
    let (status, _, body) = http_get(server.http, "/bench");
    assert_eq!(status, 200);
    assert!(String::from_utf8(body).unwrap().contains("No results yet"));
    let (rows, fits) = partiflow::bench::accuracy(true, &mut |_| {}).unwrap();
    partiflow::bench::write_accuracy(&dir.path().join("bench"), &rows, &fits).unwrap();
    let (_, _, body) = http_get(server.http, "/bench");
    let html = String::from_utf8(body).unwrap();
    assert!(
        html.contains("<img src=\"/bench/single_vortex_convergence.svg\""),
        "{html}"
    );
    let (status, head, body) = http_get(server.http, "/bench/single_vortex_convergence.svg");
    assert_eq!(status, 200);
    assert!(head.contains("image/svg+xml") && body.starts_with(b"<svg"));
    let (status, _, _) = http_get(server.http, "/bench/..%2Fjobs.sqlite");
    assert_eq!(status, 404);

    let (status, _, _) = http_get(server.http, "/api/jobs/nope");
    assert_eq!(status, 404);
    let (status, _, _) = http_get(server.http, "/api/jobs/nope/result.mcap");
    assert_eq!(status, 404);

    let (status, head, body) = http_get(server.http, "/metrics");
    let text = String::from_utf8(body).unwrap();
    assert_eq!(status, 200);
    assert!(head.contains("text/plain"));
    assert!(
        text.contains("partiflow_jobs{state=\"succeeded\"} 1"),
        "{text}"
    );
    assert!(text.contains("partiflow_queue_length 0"), "{text}");
    assert!(text.contains("partiflow_frames_written_total 6"), "{text}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_health_and_reflection_answer() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), 1).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "partiflow.v1.SimulationService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        reply.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::once(request))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("unexpected reflection reply");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"partiflow.v1.SimulationService".to_string()),
        "{names:?}"
    );
    server.stop().await;
}
