# vips-server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t vips-server .
# protoc comes vendored (protoc-bin-vendored), so the builder needs only the Rust toolchain.

FROM rust:1-bookworm AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY models models
COPY server server
COPY client client
COPY tests tests
COPY proto proto
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p vips-server -p vips-client --bins \
 && mkdir -p /out \
 && cp target/release/vips-server target/release/vips /out/

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/vips --create-home vips
COPY --from=builder /out/vips-server /out/vips /usr/local/bin/
USER vips
ENV VIPS_LISTEN=0.0.0.0:50051 \
    VIPS_METRICS_LISTEN=0.0.0.0:9090 \
    VIPS_CACHE_DIR=/var/lib/vips/rigs \
    VIPS_LOG_FORMAT=json
VOLUME ["/var/lib/vips"]
EXPOSE 50051 9090
# `vips health` exits 0 only when grpc.health.v1 reports SERVING (after warmup).
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["vips", "--endpoint", "http://127.0.0.1:50051", "health"]
# SIGTERM drains in-flight requests (VIPS_DRAIN_TIMEOUT, default 30s) before exiting.
STOPSIGNAL SIGTERM
ENTRYPOINT ["vips-server"]
