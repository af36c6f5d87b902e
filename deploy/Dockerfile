# syntax=docker/dockerfile:1
# vla-attc server image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t vla-attc .
# CPU by default. For CUDA (the `cuda` cargo feature) the builder needs the CUDA toolkit
# (nvcc) and the runtime the CUDA libraries, so name CUDA base images as well, e.g.:
#   docker build -f deploy/Dockerfile \
#     --build-arg BASE_IMAGE=nvidia/cuda:12.4.1-devel-ubuntu22.04 \
#     --build-arg RUNTIME_IMAGE=nvidia/cuda:12.4.1-runtime-ubuntu22.04 \
#     --build-arg FEATURES=cuda -t vla-attc:cuda .
# (a BASE_IMAGE without cargo gets a Rust toolchain through rustup below).
# No weights are baked in: mount checkpoints at /models (see deploy/README.md).

ARG BASE_IMAGE=rust:1-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${BASE_IMAGE} AS builder
ARG FEATURES=""
ENV CARGO_HOME=/usr/local/cargo RUSTUP_HOME=/usr/local/rustup PATH=/usr/local/cargo/bin:$PATH
# Only non-Rust base images (CUDA) lack cargo; the rust image skips this.
RUN if ! command -v cargo >/dev/null 2>&1; then \
      apt-get update && apt-get install -y --no-install-recommends ca-certificates curl build-essential \
      && curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal --default-toolchain stable \
      && rm -rf /var/lib/apt/lists/*; \
    fi
WORKDIR /src
COPY . .
# build.rs compiles the proto with protox (pure Rust): no protoc needed.
RUN cargo build --release --locked --features "$FEATURES" --bin vla-attc \
    && install -D -m 0755 target/release/vla-attc /out/vla-attc

FROM ${RUNTIME_IMAGE}
RUN groupadd --system --gid 10001 vla \
    && useradd --system --uid 10001 --gid vla --home-dir /nonexistent --no-create-home --shell /usr/sbin/nologin vla \
    && mkdir -p /models && chown vla:vla /models
COPY --from=builder /out/vla-attc /usr/local/bin/vla-attc
# Every flag also reads VLA_ATTC_<FLAG>; these are the binary's defaults, stated for clarity.
# Without VLA_ATTC_MODEL the server serves its embedded demo model (random weights).
ENV VLA_ATTC_LISTEN=0.0.0.0:50051 \
    VLA_ATTC_METRICS_LISTEN=0.0.0.0:9090 \
    TMPDIR=/tmp
# Numeric user so Kubernetes' runAsNonRoot can verify it.
USER 10001:10001
WORKDIR /tmp
# 50051: gRPC (PolicyService, health, reflection); 9090: Prometheus GET /metrics.
EXPOSE 50051 9090
# No HEALTHCHECK: Kubernetes uses gRPC health probes (deploy/k8s/deployment.yaml).
# SIGTERM drains in-flight work within --shutdown-grace, then exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["vla-attc", "serve"]
