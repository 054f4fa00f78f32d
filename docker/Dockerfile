# formation-server: the service in a small image, built in two stages.
#
#   docker build -f docker/Dockerfile -t formation-server .
#   docker run --rm -p 8080:8080 formation-server
#
# The first start makes an admin API token, keeps it in the data volume
# (/var/lib/formation/tokens, mode 0600) and prints it once, with the
# dashboard's URL that carries it. Give your own instead with
# -e FORMATION_TOKENS=admin:TOKEN or a tokens file (FORMATION_TOKENS_FILE).
# Every setting of `formation-server --help` is an environment variable;
# docs/api.md#docker says more.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# The workspace: the service at the root, the core and the tools beside
# it, and the dashboard, which the binary carries (src/http/web.rs).
# tests/container.rs fails when a folder the build reads is missing here.
COPY Cargo.toml Cargo.lock ./
COPY src src
COPY benches benches
COPY crates crates
COPY tools tools
COPY clients/web clients/web
# Cargo's downloads and target/ live in cache mounts that outlast a build,
# so a change to our sources recompiles only our crates. The image takes
# no debug info (it would be stripped), which also makes the build quicker.
ENV CARGO_PROFILE_RELEASE_DEBUG=0 \
    CARGO_PROFILE_RELEASE_STRIP=symbols
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p formation-server --bin formation-server \
 && cp target/release/formation-server /usr/local/bin/formation-server

FROM debian:bookworm-slim
# The system's CA certificates, for the cluster's tls:// to NATS servers
# with publicly signed certificates (the build stage has them already).
COPY --from=build /etc/ssl/certs/ca-certificates.crt /etc/ssl/certs/ca-certificates.crt
# An unprivileged user and group, 10001 both, with no home skeleton: its
# home is the data volume.
RUN groupadd --system --gid 10001 formation \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /var/lib/formation \
        --shell /usr/sbin/nologin formation \
 && install -d -o formation -g formation -m 0750 /var/lib/formation
COPY --from=build /usr/local/bin/formation-server /usr/local/bin/formation-server
USER formation:formation
WORKDIR /var/lib/formation
# In a container the service listens on every interface (publish the
# port), and keeps its tokens and recordings in the volume.
ENV FORMATION_LISTEN=0.0.0.0:8080 \
    FORMATION_AUTO_TOKENS_FILE=/var/lib/formation/tokens \
    RUST_LOG=info
EXPOSE 8080
VOLUME ["/var/lib/formation"]
# The probe reads the server's settings from the same environment: its
# port, and TLS when FORMATION_TLS_CERT is set. /healthz needs no token.
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
    CMD ["formation-server", "healthcheck"]
# SIGTERM starts the graceful shutdown (sockets closed with 1001, sessions
# ended, recordings finished) within 10 s.
STOPSIGNAL SIGTERM
ENTRYPOINT ["formation-server"]
