# Two map-server replicas on one PostgreSQL, behind an Envoy gRPC load balancer.
#   docker compose -f docker/compose.yaml up --build
# Clients talk to localhost:50051 (Envoy); each replica keeps its FAISS index in memory and
# catches up from the store's sequence numbers, so any replica answers for any map.
# The replicas bind 0.0.0.0 with --auth required (every call needs a token; health checks do not),
# so they start before any token exists; create one with
#   docker compose -f docker/compose.yaml run --rm server-a token create --map lab --role writer
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: sgalign
      POSTGRES_PASSWORD: sgalign
      POSTGRES_DB: sgalign
    volumes: ["pgdata:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sgalign"]
      interval: 5s
      retries: 20

  server-a: &server
    build: { context: .., dockerfile: docker/Dockerfile }
    environment:
      SGALIGN_DB: postgresql+psycopg://sgalign:sgalign@postgres:5432/sgalign
      SGALIGN_DATA_DIR: /data
    command: ["serve", "--host", "0.0.0.0", "--port", "50051", "--auth", "required"]
    restart: unless-stopped
    volumes: ["data-a:/data"]
    depends_on:
      postgres: { condition: service_healthy }

  server-b:
    <<: *server
    volumes: ["data-b:/data"]

  envoy:
    image: envoyproxy/envoy:v1.31-latest
    volumes: ["./envoy.yaml:/etc/envoy/envoy.yaml:ro"]
    ports: ["50051:50051"]
    depends_on: [server-a, server-b]

volumes:
  pgdata: {}
  data-a: {}
  data-b: {}
