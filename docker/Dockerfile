# formation-server: a small runtime image built in two stages.
#   docker build -f docker/Dockerfile -t formation-server .
#   docker run --rm -p 8080:8080 formation-server
# The build stage compiles the release binary; the runtime stage holds only
# the binary, runs as an unprivileged user, and checks its own health.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# The workspace: the service at the root, the core and the load tool beside it.
COPY Cargo.toml Cargo.lock ./
COPY src src
COPY benches benches
COPY crates crates
COPY tools tools
RUN cargo build --release --locked -p formation-server --bin formation-server \
 && strip target/release/formation-server

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/formation --create-home formation
COPY --from=build /src/target/release/formation-server /usr/local/bin/formation-server
USER formation
WORKDIR /var/lib/formation
# Inside a container the service listens on every interface; publish the port.
ENV FORMATION_LISTEN=0.0.0.0:8080 \
    RUST_LOG=info
EXPOSE 8080
VOLUME ["/var/lib/formation"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
    CMD ["formation-server", "healthcheck", "--url", "127.0.0.1:8080"]
# SIGTERM starts the graceful shutdown (sockets closed with 1001, sessions ended).
STOPSIGNAL SIGTERM
ENTRYPOINT ["formation-server"]
