//! Types generated from `proto/`: the API (`partiflow.v1`) and the Foxglove
//! schemas written into MCAP files.
#![allow(missing_docs, clippy::all)]

/// The partiflow API.
pub mod v1 {
    tonic::include_proto!("partiflow.v1");
}

/// Foxglove message schemas (`foxglove.PointCloud`, `foxglove.Grid`).
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// Encoded descriptor set of the API, for gRPC reflection.
pub const API_DESCRIPTOR: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/partiflow_v1_descriptor.bin"));
/// Descriptor set embedded as the `foxglove.PointCloud` MCAP schema.
pub const POINT_CLOUD_SCHEMA: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/foxglove_PointCloud.bin"));
/// Descriptor set embedded as the `foxglove.Grid` MCAP schema.
pub const GRID_SCHEMA: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/foxglove_Grid.bin"));
