#!/usr/bin/env bash
# The container image, built and checked as a user would run it, with
# podman (rootful) and no container registry needed. .ci/run calls it;
# it works the same by hand, as root, from a clean checkout:
#
#   bash docker/ci.sh bases    # podman and the base images only
#   bash docker/ci.sh build    # the same, then docker/Dockerfile as it is
#   bash docker/ci.sh check    # runs the image and checks it; exits 1 on any FAIL
#   bash docker/ci.sh compose  # docker/compose.yaml with podman-compose: one server, the cluster
#
# The base images (debian:bookworm-slim, and the rust: image the
# Dockerfile names) are pulled when a registry answers, and otherwise made
# here: Debian's with debootstrap from the mirror apt uses, the rust one
# from it with this machine's own Rust toolchain.
#
# Environment: CONTAINER_STATE (work folder, default /var/tmp/formation-container),
# CONTAINER_PORT (loopback port for the checks, default 18480),
# CONTAINER_NICE (niceness of the build, default 19), CONTAINER_CPU_SHARES
# (the build's CPU weight, default none: a process's own).
set -euo pipefail
cd "$(dirname "$0")/.."

STATE=${CONTAINER_STATE:-/var/tmp/formation-container}
PORT=${CONTAINER_PORT:-18480}
IMAGE=formation-server
BASE=debian:bookworm-slim
RUST_IMAGE=$(awk 'toupper($1) == "FROM" && $2 ~ /^rust:/ {print $2; exit}' docker/Dockerfile)
mkdir -p "$STATE"
export CONTAINERS_CONF="$STATE/containers.conf"
[ -f "$CONTAINERS_CONF" ] || : >"$CONTAINERS_CONF"

say() { printf '[container %s] %s\n' "$(date +%T)" "$*" >&"${SAY_FD:-2}"; }
die() { say "error: $*"; exit 1; }

# Settings under which a container runs on this machine, kept in a
# containers.conf of our own: sandboxes without systemd, with cgroups v1
# or with low hard limits need runc, cgroupfs, file events and the host's
# ulimits.
engine_settings() {
    local nofile nproc
    nofile=$(ulimit -Hn); [ "$nofile" = unlimited ] && nofile=1048576
    nproc=$(ulimit -Hu); { [ "$nproc" = unlimited ] || [ "$nproc" -gt 32768 ]; } && nproc=32768
    for runtime in "" runc; do
        {
            echo "[containers]"
            echo "default_ulimits = [\"nofile=$nofile:$nofile\", \"nproc=$nproc:$nproc\"]"
            echo "[engine]"
            [ -n "$runtime" ] && echo "runtime = \"$runtime\""
            echo 'cgroup_manager = "cgroupfs"'
            echo 'events_logger = "file"'
        } >"$CONTAINERS_CONF"
        podman run --rm --network none "$BASE" true >"$STATE/probe.log" 2>&1 && return 0
    done
    die "no container runs here: $(tail -2 "$STATE/probe.log")"
}

have() { podman image exists "$1"; }

# Tags an image under both the short and the docker.io name, so that FROM
# finds it with --pull=never.
tag_both() {
    have "docker.io/library/$1" || podman tag "localhost/$1" "docker.io/library/$1"
    have "localhost/$1" || podman tag "docker.io/library/$1" "localhost/$1"
}

pull() { timeout 120 podman pull -q "docker.io/library/$1" >/dev/null 2>&1; }

debian_image() {
    if have "docker.io/library/$BASE" || have "localhost/$BASE" || pull "$BASE"; then tag_both "$BASE"; return; fi
    local mirror root
    mirror=$(awk '/^URIs:/ && $2 !~ /security/ && $2 ~ /debian/ {print $2; exit}' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
    [ -n "$mirror" ] || mirror=$(awk '$1 == "deb" && $3 == "bookworm" {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
    [ -n "$mirror" ] || mirror=http://deb.debian.org/debian
    root="$STATE/rootfs"
    rm -rf "$root"
    say "no registry: making $BASE with debootstrap from $mirror"
    nice -n 19 debootstrap --variant=minbase bookworm "$root" "$mirror" >"$STATE/debootstrap.log" 2>&1 \
        || die "debootstrap failed (see $STATE/debootstrap.log)"
    # As the official image: this machine's apt sources, no lists, caches or docs.
    rm -f "$root/etc/apt/sources.list"
    if ls /etc/apt/sources.list.d/*.sources >/dev/null 2>&1; then
        cat /etc/apt/sources.list.d/*.sources >"$root/etc/apt/sources.list.d/debian.sources"
    else
        printf 'deb %s bookworm main\n' "$mirror" >"$root/etc/apt/sources.list"
    fi
    rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb \
        "$root"/var/log/* "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/locale/* "$root/etc/resolv.conf"
    : >"$root/etc/hostname"
    tar --numeric-owner -C "$root" -c . | podman import -q \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["bash"]' - "localhost/$BASE" >"$STATE/import.log" 2>&1 \
        || die "podman import failed (see $STATE/import.log)"
    rm -rf "$root"
    tag_both "$BASE"
}

rust_image() {
    if have "docker.io/library/$RUST_IMAGE" || have "localhost/$RUST_IMAGE" || pull "$RUST_IMAGE"; then tag_both "$RUST_IMAGE"; return; fi
    local want host sysroot triple ctx
    want=${RUST_IMAGE#rust:}; want=${want%%-*}
    host=$(rustc --version | awk '{print $2}')
    case "$host" in "$want" | "$want".*) ;; *) say "note: the Dockerfile asks for Rust $want; this machine's $host goes into $RUST_IMAGE" ;; esac
    sysroot=$(rustc --print sysroot)
    triple=$(rustc -vV | awk '/^host:/ {print $2}')
    ctx="$STATE/rust-context"
    rm -rf "$ctx"; mkdir -p "$ctx/toolchain"
    say "no registry: making $RUST_IMAGE from $BASE and this machine's Rust $host"
    tar -C "$sysroot" --exclude=./share/doc --exclude=./share/man -c . | tar -C "$ctx/toolchain" -x
    # The official image's layout: rustup's homes, cargo on the PATH, gcc
    # and libc6-dev to link, ca-certificates.
    cat >"$ctx/Containerfile" <<EOF
FROM $BASE
ENV RUSTUP_HOME=/usr/local/rustup CARGO_HOME=/usr/local/cargo \\
    PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin RUST_VERSION=$host
RUN apt-get update \\
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ca-certificates gcc libc6-dev \\
 && rm -rf /var/lib/apt/lists/*
COPY toolchain /usr/local/rustup/toolchains/$host-$triple
RUN mkdir -p "\$CARGO_HOME/bin" \\
 && for b in /usr/local/rustup/toolchains/$host-$triple/bin/*; do ln -s "\$b" "\$CARGO_HOME/bin/"; done \\
 && chmod -R a+w "\$RUSTUP_HOME" "\$CARGO_HOME" && cargo --version
EOF
    nice -n 19 podman build -q --pull=never -t "localhost/$RUST_IMAGE" "$ctx" >"$STATE/rust-image.log" 2>&1 \
        || die "making $RUST_IMAGE failed (see $STATE/rust-image.log)"
    rm -rf "$ctx"
    tag_both "$RUST_IMAGE"
}

bases() {
    [ "$(id -u)" = 0 ] || die "run as root (rootful podman; debootstrap needs root)"
    local need=()
    for t in podman runc debootstrap curl openssl; do command -v "$t" >/dev/null || need+=("$t"); done
    if [ ${#need[@]} -gt 0 ]; then
        say "installing ${need[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            podman runc debootstrap curl openssl ca-certificates uidmap slirp4netns containernetworking-plugins iptables >/dev/null
    fi
    debian_image
    engine_settings
    rust_image
}

build() {
    bases
    # --format docker keeps HEALTHCHECK (podman's default OCI format drops
    # it). A machine whose HTTPS goes through a proxy with its own CA
    # (in /usr/local/share/ca-certificates) lends the build its CAs.
    local flags=(--pull=never --format docker)
    # CONTAINER_CPU_SHARES: the build's CPU weight (1024 is a process's
    # own); CI gives it 2 so that it only takes what the tests leave.
    [ -n "${CONTAINER_CPU_SHARES:-}" ] && flags+=(--cpu-shares "$CONTAINER_CPU_SHARES")
    if ls /usr/local/share/ca-certificates/*.crt >/dev/null 2>&1; then flags+=(-v /etc/ssl/certs:/etc/ssl/certs:ro); fi
    say "podman build ${flags[*]} -f docker/Dockerfile -t $IMAGE ."
    local t0=$SECONDS
    nice -n "${CONTAINER_NICE:-19}" podman build "${flags[@]}" -f docker/Dockerfile -t "$IMAGE" . >"$STATE/build.log" 2>&1 \
        || { tail -30 "$STATE/build.log" >&2; die "the image did not build (all of it in $STATE/build.log)"; }
    say "built $IMAGE in $((SECONDS - t0)) s: $(podman image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "%.0f MB", $1 / 1e6}')"
}

# ---------------------------------------------------------------- the checks
FAILED=0
RESULTS=()
pass() { RESULTS+=("PASS  $*"); say "PASS $*"; }
fail() { RESULTS+=("FAIL  $*"); say "FAIL $*"; FAILED=$((FAILED + 1)); }
expect() { # NAME, then a command that must succeed
    local name=$1; shift
    if "$@"; then pass "$name"; else fail "$name"; fi
}
URL="http://127.0.0.1:$PORT"
CONTAINERS=(fc-plain fc-env fc-file fc-tls fc-json fc-ro)
cleanup() {
    for c in "${CONTAINERS[@]}"; do podman rm -f -v -t 2 "$c" >/dev/null 2>&1 || true; done
    podman volume rm -f fc-data fc-ro-data >/dev/null 2>&1 || true
}
# Until GET URL answers 200, up to 30 s; extra curl arguments after the URL.
wait_up() {
    local url=$1; shift
    for _ in $(seq 1 60); do
        curl -fsS -o /dev/null "$@" "$url" 2>/dev/null && return 0
        sleep 0.5
    done
    return 1
}
status() { curl -s -o /dev/null -w '%{http_code}' "$@"; }
hex() { od -An -N24 -tx1 /dev/urandom | tr -d ' \n'; }
healthy() { podman healthcheck run "$1" >/dev/null 2>&1; }
# The first file in a volume's recordings folder (its mount point, $1),
# waiting up to 20 s for one.
first_recording() {
    for _ in $(seq 1 40); do
        ls "$1/recordings" 2>/dev/null | head -1 | grep . && return 0
        sleep 0.5
    done
}
no_colour() { ! podman logs "$1" 2>&1 | grep -q $'\x1b\['; }

check() {
    podman image exists "$IMAGE" || die "no image $IMAGE: run 'bash docker/ci.sh build' first"
    [ -s "$CONTAINERS_CONF" ] || engine_settings
    # podman's own complaints (no systemd for health check timers, here)
    # go to a log; what the checks say goes to the terminal.
    exec 3>&2 2>>"$STATE/podman.log"
    SAY_FD=3
    cleanup
    trap cleanup EXIT
    local out token

    # 1. The Dockerfile's own example, with no tokens: the first start
    # makes an admin token, prints it once with the dashboard's URL, and
    # the API wants it.
    podman run -d --name fc-plain -p "127.0.0.1:$PORT:8080" "$IMAGE" >/dev/null
    expect "the Dockerfile's 'run -p 8080:8080 $IMAGE' serves /healthz" wait_up "$URL/healthz"
    out=$(podman logs fc-plain 2>/dev/null)
    token=$(printf '%s\n' "$out" | awk '$1 == "admin" && $2 == "token" {print $3; exit}')
    if [ ${#token} = 48 ] && printf '%s\n' "$out" | grep -q "dashboard  *http://127.0.0.1:8080/#access_token=$token"; then
        pass "the first start printed its admin token and the dashboard URL that carries it"
    else
        fail "no admin token and dashboard URL in the output: $(printf '%s' "$out" | head -5 | tr '\n' '|')"
    fi
    expect "GET /v1/sessions without a token: 401" [ "$(status "$URL/v1/sessions")" = 401 ]
    expect "GET /v1/sessions with the printed token: 200" [ "$(status -H "Authorization: Bearer $token" "$URL/v1/sessions")" = 200 ]
    expect "the dashboard's page loads" [ "$(status "$URL/")" = 200 ]
    expect "the tokens file is the user's alone (mode 600, uid 10001)" \
        [ "$(podman exec fc-plain stat -c '%a %u' /var/lib/formation/tokens)" = "600 10001" ]
    expect "runs as uid 10001, gid 10001, not root" [ "$(podman exec fc-plain sh -c 'echo $(id -u) $(id -g)')" = "10001 10001" ]
    expect "no home skeleton in the data volume" [ -z "$(podman exec fc-plain sh -c 'ls -A /var/lib/formation | grep "^\.bash\|^\.profile"')" ]
    expect "the CA certificates are there" podman exec fc-plain test -s /etc/ssl/certs/ca-certificates.crt
    expect "the HEALTHCHECK passes" healthy fc-plain
    podman stop -t 15 fc-plain >/dev/null
    podman start fc-plain >/dev/null
    wait_up "$URL/healthz" || true
    # podman's log collector may show the second start's lines a moment
    # after it serves, so this looks again for up to 10 s.
    kept() {
        for _ in $(seq 1 20); do
            [ "$(status -H "Authorization: Bearer $token" "$URL/v1/sessions")" = 200 ] &&
                [ "$(podman logs fc-plain 2>/dev/null | grep -c '^  admin token')" = 1 ] &&
                podman logs fc-plain 2>/dev/null | grep -q '^  API tokens  *in /var/lib/formation/tokens' &&
                return 0
            sleep 0.5
        done
        echo "after the restart: $(status -H "Authorization: Bearer $token" "$URL/v1/sessions") with the token;" \
            "the logs: $(podman logs fc-plain 2>&1 | tail -8 | tr '\n' '|')" >&2
        return 1
    }
    expect "a restart keeps the token and does not print it again" kept
    expect "no colour codes in the logs" no_colour fc-plain
    podman rm -f -v -t 2 fc-plain >/dev/null

    # 2. docs/api.md's form: tokens from the environment; none is made.
    token=$(hex)
    podman run -d --name fc-env -p "127.0.0.1:$PORT:8080" -e "FORMATION_TOKENS=admin:$token" "$IMAGE" >/dev/null
    expect "run -e FORMATION_TOKENS=admin:TOKEN serves /healthz" wait_up "$URL/healthz"
    expect "with tokens given: 401 without one" [ "$(status "$URL/v1/presets")" = 401 ]
    expect "with tokens given: 200 with one" [ "$(status -H "Authorization: Bearer $token" "$URL/v1/presets")" = 200 ]
    expect "with tokens given, no tokens file is made" podman exec fc-env test ! -e /var/lib/formation/tokens
    podman rm -f -v -t 2 fc-env >/dev/null

    # 3. The compose file's way: a tokens file as a secret, a named volume;
    # recordings in it, finished by a graceful stop.
    token=$(hex)
    printf 'admin %s\nviewer %s\n' "$token" "$(hex)" >"$STATE/tokens"
    chmod 644 "$STATE/tokens"
    podman run -d --name fc-file -p "127.0.0.1:$PORT:8080" -v fc-data:/var/lib/formation \
        -v "$STATE/tokens:/run/secrets/formation_tokens:ro" -e FORMATION_TOKENS_FILE=/run/secrets/formation_tokens "$IMAGE" >/dev/null
    expect "with a tokens file (FORMATION_TOKENS_FILE) it serves /healthz" wait_up "$URL/healthz"
    expect "with a tokens file: 401 without a token, 200 with one" \
        [ "$(status "$URL/v1/sessions")/$(status -H "Authorization: Bearer $token" "$URL/v1/sessions")" = 401/200 ]
    expect "the HEALTHCHECK passes" healthy fc-file
    local mp rec
    mp=$(podman volume inspect fc-data --format '{{.Mountpoint}}')
    rec=$(first_recording "$mp")
    expect "a recording appears in the volume ($rec)" [ -n "$rec" ]
    local t0 took code
    t0=$(date +%s%N)
    podman stop -t 15 fc-file >/dev/null
    took=$(( ($(date +%s%N) - t0) / 1000000 ))
    code=$(podman inspect fc-file --format '{{.State.ExitCode}}')
    expect "SIGTERM (podman stop): exit $code in $took ms, within 15 s" [ "$code" = 0 -a "$took" -lt 15000 ]
    expect "after the stop the recording is complete (.mcap, no .partial)" \
        sh -c "ls '$mp/recordings'/*.mcap >/dev/null 2>&1 && ! ls '$mp/recordings'/*.partial >/dev/null 2>&1"
    expect "no colour codes in the logs" no_colour fc-file
    podman rm -f -v -t 2 fc-file >/dev/null

    # 4. TLS on another port: the HEALTHCHECK follows both.
    local tls="$STATE/tls"
    mkdir -p "$tls"
    openssl req -x509 -newkey rsa:2048 -nodes -keyout "$tls/key.pem" -out "$tls/cert.pem" -days 2 -subj /CN=localhost \
        -addext subjectAltName=DNS:localhost,IP:127.0.0.1 >/dev/null 2>&1
    chmod 644 "$tls"/*.pem
    podman run -d --name fc-tls -p "127.0.0.1:$PORT:9443" -v "$tls:/tls:ro" -e FORMATION_LISTEN=0.0.0.0:9443 \
        -e FORMATION_TLS_CERT=/tls/cert.pem -e FORMATION_TLS_KEY=/tls/key.pem "$IMAGE" >/dev/null
    expect "with TLS on port 9443 it serves https://.../healthz" wait_up "https://127.0.0.1:$PORT/healthz" --cacert "$tls/cert.pem"
    expect "with TLS on port 9443 the HEALTHCHECK passes" healthy fc-tls
    podman rm -f -v -t 2 fc-tls >/dev/null

    # 5. Logs for log shippers: one JSON object a line.
    podman run -d --name fc-json -p "127.0.0.1:$PORT:8080" -e FORMATION_LOG_FORMAT=json "$IMAGE" >/dev/null
    wait_up "$URL/healthz" || true
    podman stop -t 15 fc-json >/dev/null
    podman logs fc-json 2>&1 >/dev/null | head -50 >"$STATE/json.log" || true
    expect "FORMATION_LOG_FORMAT=json: every log line is a JSON object ($(wc -l <"$STATE/json.log") lines)" \
        python3 -c 'import json, sys; lines = open(sys.argv[1]).read().splitlines(); assert lines; [json.loads(l)["level"] for l in lines]' "$STATE/json.log"
    podman rm -f -v -t 2 fc-json >/dev/null

    # 6. A read-only root file system, as deploy/kubernetes/ runs it:
    # everything it writes is in the volume.
    podman run -d --name fc-ro --read-only -p "127.0.0.1:$PORT:8080" -v fc-ro-data:/var/lib/formation "$IMAGE" >/dev/null
    expect "with a read-only root file system it serves /healthz" wait_up "$URL/healthz"
    mp=$(podman volume inspect fc-ro-data --format '{{.Mountpoint}}')
    rec=$(first_recording "$mp")
    expect "with a read-only root file system it records ($rec)" [ -n "$rec" ]
    podman stop -t 15 fc-ro >/dev/null
    expect "with a read-only root file system it stops with exit 0" [ "$(podman inspect fc-ro --format '{{.State.ExitCode}}')" = 0 ]
    podman rm -f -v -t 2 fc-ro >/dev/null

    echo
    echo "container checks of $IMAGE ($(podman image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "%.0f MB", $1 / 1e6}'); podman's own messages in $STATE/podman.log):"
    printf '  %s\n' "${RESULTS[@]}"
    [ "$FAILED" = 0 ]
}

# ---------------------------------------------------------------- compose
# docker/compose.yaml as its comments say, with podman-compose (Docker
# Compose v2 is the target; podman-compose 1.0.3 is what Debian has): the
# single server, then the cluster profile's NATS and three nodes. A copy
# of the file publishes the ports on loopback only, at 18490 and up.
compose() {
    podman image exists "$IMAGE" || die "no image $IMAGE: run 'bash docker/ci.sh build' first"
    command -v podman-compose >/dev/null || die "podman-compose is not installed"
    exec 3>&2 2>>"$STATE/podman.log"
    SAY_FD=3
    # The cluster's NATS: a stand-in from Debian's nats-server when no
    # registry has nats:2.10-alpine.
    local nats
    nats=$(awk '$1 == "image:" && $2 ~ /^nats:/ {print $2; exit}' docker/compose.yaml)
    if ! have "$nats" && ! pull "$nats"; then
        printf 'FROM %s\nRUN apt-get update && apt-get install -y --no-install-recommends nats-server && rm -rf /var/lib/apt/lists/*\nENTRYPOINT ["nats-server"]\n' "$BASE" >"$STATE/nats.Containerfile"
        podman build -q --pull=never -t "localhost/$nats" -f "$STATE/nats.Containerfile" "$STATE" >/dev/null || die "making $nats failed"
        podman tag "localhost/$nats" "docker.io/library/$nats"
    fi
    local file="$STATE/compose.yaml" project=fcompose
    sed -e "s|context: \.\.|context: $PWD|" -e 's|"8080:8080"|"127.0.0.1:18490:8080"|' \
        -e 's|"808\([1-3]\):8080"|"127.0.0.1:1849\1:8080"|' docker/compose.yaml >"$file"
    local pc=(podman-compose -p "$project" -f "$file")
    "${pc[@]}" down -v >/dev/null 2>&1 || true
    trap '"${pc[@]}" down -v >/dev/null 2>&1 || true' EXIT
    local token

    "${pc[@]}" up -d formation >>"$STATE/compose.log" 2>&1
    expect "compose: 'up formation' serves /healthz" wait_up "http://127.0.0.1:18490/healthz"
    token=$(podman logs "${project}_formation_1" 2>/dev/null | awk '$1 == "admin" && $2 == "token" {print $3; exit}')
    expect "compose: the first start's token is in the logs, and lets in" \
        [ "$(status "http://127.0.0.1:18490/v1/sessions")/$(status -H "Authorization: Bearer $token" "http://127.0.0.1:18490/v1/sessions")" = 401/200 ]
    "${pc[@]}" down -v >>"$STATE/compose.log" 2>&1

    "${pc[@]}" up -d nats node-a node-b node-c >>"$STATE/compose.log" 2>&1
    local n up=1
    for n in 1 2 3; do wait_up "http://127.0.0.1:1849$n/healthz" || up=; done
    expect "compose cluster: nats and three nodes serve /healthz" [ -n "$up" ]
    token=$(podman logs "${project}_node-a_1" 2>/dev/null | awk '$1 == "admin" && $2 == "token" {print $3; exit}')
    lists() { # every node lets node-a's token in and lists the demo, run by node-a
        local n
        for n in 1 2 3; do
            curl -fsS -H "Authorization: Bearer $token" "http://127.0.0.1:1849$n/v1/sessions" | grep -q '"node":"node-a"' || return 1
        done
    }
    local seen=
    for _ in $(seq 1 20); do lists && { seen=1; break; }; sleep 0.5; done
    expect "compose cluster: node-a's token lets in on every node, and every node lists its demo" [ -n "$seen" ]
    "${pc[@]}" down -v >>"$STATE/compose.log" 2>&1
    podman network rm -f "${project}_default" >/dev/null 2>&1 || true
    trap - EXIT

    echo
    echo "compose checks of docker/compose.yaml (podman-compose; its output in $STATE/compose.log):"
    printf '  %s\n' "${RESULTS[@]}"
    [ "$FAILED" = 0 ]
}

case "${1:-}" in
    bases) bases ;;
    build) build ;;
    check) check ;;
    compose) compose ;;
    *) echo "usage: bash docker/ci.sh bases|build|check|compose" >&2; exit 2 ;;
esac
