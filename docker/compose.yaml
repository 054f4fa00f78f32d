# The service with its port and a volume for its data (tokens, recordings):
#   docker compose -f docker/compose.yaml up --build
# Its first start makes an admin token and prints it, with the dashboard's
# URL that carries it (`docker compose -f docker/compose.yaml logs formation`
# shows it again; it is kept in the volume, /var/lib/formation/tokens).
#
# Or a cluster (docs/cluster.md): NATS with JetStream and three nodes, each
# serving every session on its own port (8081, 8082, 8083); node-a makes
# the admin token, and the others read it from node-a's volume:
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
      # The names clients reach it by (localhost always works):
      # FORMATION_ALLOWED_HOSTS: "formation.example.org"
      # Any setting of `formation-server --help` can be given the same way:
      # FORMATION_MAX_SESSIONS: "500"
      # Your own tokens instead of the one made on the first start: make
      # docker/tokens, one `ROLE TOKEN` a line (git and the build ignore it),
      #   printf 'admin %s\noperator %s\nviewer %s\n' $(openssl rand -hex 24) $(openssl rand -hex 24) $(openssl rand -hex 24) > docker/tokens
      # and uncomment this, the `secrets:` below, and the one at the end.
      # FORMATION_TOKENS_FILE: /run/secrets/formation_tokens
    # secrets:
    #   - formation_tokens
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
      # Every node needs the same tokens, and the names clients reach any
      # node by: a request is judged by the node the client reached and
      # again, by its token, by the node that runs the session. node-a
      # makes the tokens on its first start (in its volume); the others
      # read them from there.
      # FORMATION_ALLOWED_HOSTS: "formation.example.org"
      RUST_LOG: "info"
    # A node told to stop hands its sessions to the others first (up to
    # 20 s), then shuts down (up to 10 s).
    stop_grace_period: 35s
    restart: unless-stopped

  node-b:
    <<: *node
    depends_on: &after-node-a
      nats:
        condition: service_started
      node-a:
        condition: service_healthy
    ports:
      - "8082:8080"
    volumes:
      - node-b-data:/var/lib/formation
      - node-a-data:/var/lib/node-a:ro
    environment:
      <<: *node-env
      FORMATION_NODE_NAME: "node-b"
      FORMATION_TOKENS_FILE: /var/lib/node-a/tokens
      # One demo session for the whole cluster, started by node-a.
      FORMATION_NO_DEMO: "true"

  node-c:
    <<: *node
    depends_on: *after-node-a
    ports:
      - "8083:8080"
    volumes:
      - node-c-data:/var/lib/formation
      - node-a-data:/var/lib/node-a:ro
    environment:
      <<: *node-env
      FORMATION_NODE_NAME: "node-c"
      FORMATION_TOKENS_FILE: /var/lib/node-a/tokens
      FORMATION_NO_DEMO: "true"

volumes:
  formation-data: {}
  nats-data: {}
  node-a-data: {}
  node-b-data: {}
  node-c-data: {}

# Your own tokens (see the formation service): uncomment with the two above.
# secrets:
#   formation_tokens:
#     file: ./tokens
