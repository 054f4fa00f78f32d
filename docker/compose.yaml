# The service with its port and a volume for its data (recordings live here).
#   docker compose -f docker/compose.yaml up --build
#
# Or a cluster (docs/cluster.md): NATS with JetStream and three nodes, each
# serving every session on its own port (8081, 8082, 8083):
#   docker compose -f docker/compose.yaml --profile cluster up --build node-a node-b node-c
services:
  formation:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: formation-server:latest
    ports:
      - "8080:8080"
    volumes:
      - formation-data:/var/lib/formation
    environment:
      FORMATION_LISTEN: "0.0.0.0:8080"
      RUST_LOG: "info"
      # Beyond loopback the server needs API tokens (docs/security.md).
      # Make docker/tokens first, one `ROLE TOKEN` a line, e.g.
      #   printf 'admin %s\noperator %s\nviewer %s\n' $(openssl rand -hex 24) $(openssl rand -hex 24) $(openssl rand -hex 24) > docker/tokens
      FORMATION_TOKENS_FILE: /run/secrets/formation_tokens
      # The names clients reach it by (localhost always works):
      # FORMATION_ALLOWED_HOSTS: "formation.example.org"
      # Any setting of `formation-server --help` can be given the same way:
      # FORMATION_MAX_SESSIONS: "500"
    secrets:
      - formation_tokens
    # Shutdown takes at most 10 s; give it a little more before SIGKILL.
    stop_grace_period: 15s
    restart: unless-stopped

  # The cluster profile. NATS keeps the cluster's state (nodes, the
  # session directory, every session's spec and command log) in JetStream.
  nats:
    profiles: ["cluster"]
    image: nats:2.10-alpine
    command: ["-js", "-sd", "/data", "-m", "8222"]
    volumes:
      - nats-data:/data
    restart: unless-stopped

  node-a: &node
    profiles: ["cluster"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: formation-server:latest
    depends_on: [nats]
    ports:
      - "8081:8080"
    volumes:
      - node-a-data:/var/lib/formation
    environment: &node-env
      FORMATION_LISTEN: "0.0.0.0:8080"
      FORMATION_NATS_URL: "nats://nats:4222"
      FORMATION_NODE_NAME: "node-a"
      FORMATION_TOKENS_FILE: /run/secrets/formation_tokens
      # Every node needs the same tokens, and the names clients reach any
      # node by: a request is judged by the node the client reached and
      # again, by its token, by the node that runs the session.
      # FORMATION_ALLOWED_HOSTS: "formation.example.org"
      RUST_LOG: "info"
    secrets:
      - formation_tokens
    # A node told to stop hands its sessions to the others first (up to
    # 20 s), then shuts down (up to 10 s).
    stop_grace_period: 35s
    restart: unless-stopped

  node-b:
    <<: *node
    ports:
      - "8082:8080"
    volumes:
      - node-b-data:/var/lib/formation
    environment:
      <<: *node-env
      FORMATION_NODE_NAME: "node-b"
      # One demo session for the whole cluster, started by node-a.
      FORMATION_NO_DEMO: "true"

  node-c:
    <<: *node
    ports:
      - "8083:8080"
    volumes:
      - node-c-data:/var/lib/formation
    environment:
      <<: *node-env
      FORMATION_NODE_NAME: "node-c"
      FORMATION_NO_DEMO: "true"

volumes:
  formation-data: {}
  nats-data: {}
  node-a-data: {}
  node-b-data: {}
  node-c-data: {}

secrets:
  formation_tokens:
    file: ./tokens
