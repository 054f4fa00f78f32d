# The service with its port and a volume for its data (recordings live here).
#   docker compose -f docker/compose.yaml up --build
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

volumes:
  formation-data: {}

secrets:
  formation_tokens:
    file: ./tokens
