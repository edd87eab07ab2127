//! The service's front: the tonic gRPC server (with health checking and
//! reflection) and the axum HTTP server, both over one [`Jobs`] service.
//! Handlers never run solvers: they only talk to the job service, and run
//! store calls on blocking threads.
pub mod grpc;
pub mod http;
mod svg;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;

use crate::jobs::Jobs;
use crate::proto::v1::simulation_service_server::SimulationServiceServer;

/// Errors starting or running the servers.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A listener failed.
    #[error("listening: {0}")]
    Io(#[from] std::io::Error),
    /// The gRPC server failed.
    #[error("gRPC server: {0}")]
    Grpc(#[from] tonic::transport::Error),
    /// Reflection could not load the API descriptors.
    #[error("gRPC reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
}

/// The bound addresses of a running server.
#[derive(Debug, Clone, Copy)]
pub struct Bound {
    /// gRPC address.
    pub grpc: SocketAddr,
    /// HTTP address.
    pub http: SocketAddr,
}

/// Binds both listeners (port 0 picks a free port).
pub async fn bind(
    grpc: SocketAddr,
    http: SocketAddr,
) -> Result<(TcpListener, TcpListener, Bound), ServeError> {
    let g = TcpListener::bind(grpc).await?;
    let h = TcpListener::bind(http).await?;
    let bound = Bound {
        grpc: g.local_addr()?,
        http: h.local_addr()?,
    };
    Ok((g, h, bound))
}

/// Serves gRPC and HTTP on the given listeners until `shutdown` resolves.
pub async fn serve(
    jobs: Arc<Jobs>,
    grpc: TcpListener,
    http: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<SimulationServiceServer<grpc::Api>>()
        .await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::API_DESCRIPTOR)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::API_DESCRIPTOR)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let signal = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|stop| *stop).await;
    };

    let grpc_server = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(SimulationServiceServer::new(grpc::Api::new(jobs.clone())))
        .serve_with_incoming_shutdown(TcpListenerStream::new(grpc), signal(stop_rx.clone()));
    let http_server = axum::serve(http, http::router(jobs)).with_graceful_shutdown(signal(stop_rx));
    let (g, h) = tokio::join!(grpc_server, http_server);
    g?;
    h?;
    Ok(())
}
