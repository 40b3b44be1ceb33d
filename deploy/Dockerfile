# The drfsearch image: one binary (`drfsearch`, every role: coordinator, worker, trainer,
# clients) on a slim Debian runtime with CA certificates, running as a non-root user.
#
#   docker build -f deploy/Dockerfile -t drfsearch:local .      # from the repository root
#
# No protoc (the proto crate compiles .proto files with protox), no Python and no toolchain at
# run time; SQLite is linked in. The base images are build arguments so a machine without a
# registry can tag locally made images with these names (deploy/container-check.sh).
ARG RUST_IMAGE=rust:1-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS builder
WORKDIR /src
COPY . .
# Only the binary's crate and what it links (not the tests' or benchmarks' dependencies).
RUN cargo build --release --locked -p drfsearch \
    && install -D -m 0755 target/release/drfsearch /out/drfsearch

FROM ${RUNTIME_IMAGE}
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 drfsearch \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/drfsearch --create-home \
        --shell /usr/sbin/nologin drfsearch \
    && install -d -o 10001 -g 10001 /var/lib/drfsearch/db /var/lib/drfsearch/trainer
COPY --from=builder /out/drfsearch /usr/local/bin/drfsearch
# A new named volume mounted on db/ or trainer/ starts with this ownership.
USER 10001:10001
WORKDIR /var/lib/drfsearch
# gRPC (coordinator) and Prometheus (coordinator 9100; workers and trainers 9101).
EXPOSE 50051 9100 9101
# The coordinator's health; search workers and trainers serve no gRPC, so their compose
# services and Kubernetes pods switch this off (they are checked through the coordinator's
# `drfsearch_workers_live` instead). `DRFSEARCH_HEALTH_ADDR` moves it.
HEALTHCHECK --interval=10s --timeout=6s --start-period=15s --retries=3 \
    CMD ["drfsearch", "health", "--timeout-s", "5"]
ENTRYPOINT ["drfsearch"]
CMD ["--help"]
