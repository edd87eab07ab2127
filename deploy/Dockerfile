# syntax=docker/dockerfile:1
#
# partiflow server image. Build from the repository root:
#     docker build -f deploy/Dockerfile -t partiflow .
# (deploy/Dockerfile.dockerignore keeps build outputs out of the context.)

# ---- build ---------------------------------------------------------------
FROM rust:1-bookworm AS builder
WORKDIR /src
COPY . .
# The .proto files are compiled by a pure-Rust compiler in build.rs: no protoc.
# The cache mounts keep crates and incremental state between builds; the
# binary is copied out because the target mount is not part of the layer.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/usr/local/cargo/git \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked \
    && install -m 0755 target/release/partiflow /usr/local/bin/partiflow

# ---- runtime -------------------------------------------------------------
FROM debian:bookworm-slim
RUN groupadd --system --gid 10001 partiflow \
    && useradd --system --uid 10001 --gid partiflow \
        --home-dir /var/lib/partiflow --shell /usr/sbin/nologin partiflow \
    && install -d -m 0750 -o partiflow -g partiflow /var/lib/partiflow
COPY --from=builder /usr/local/bin/partiflow /usr/local/bin/partiflow

USER partiflow:partiflow
WORKDIR /var/lib/partiflow
VOLUME ["/var/lib/partiflow"]
# 50051: gRPC API; 8080: HTTP (health, job list, result downloads).
EXPOSE 50051 8080
STOPSIGNAL SIGTERM
ENTRYPOINT ["partiflow"]
CMD ["serve", "--data-dir", "/var/lib/partiflow", "--grpc", "0.0.0.0:50051", "--http", "0.0.0.0:8080"]
