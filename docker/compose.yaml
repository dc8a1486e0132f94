# Local stack: one vips-server with a persisted rig cache.
#   docker compose -f docker/compose.yaml up --build
#   vips --endpoint http://127.0.0.1:50051 info
services:
  vips-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vips-server:latest
    ports:
      - "50051:50051"   # gRPC
      - "9090:9090"     # Prometheus metrics (/metrics)
    environment:
      VIPS_MAX_IN_FLIGHT: "64"
      VIPS_MAX_DEADLINE: "60s"
      VIPS_CACHE_BYTES: "536870912"
      VIPS_LOG_FORMAT: json
      # VIPS_AUTH_TOKEN: change-me
    volumes:
      - vips-rigs:/var/lib/vips
    stop_signal: SIGTERM
    stop_grace_period: 40s
    healthcheck:
      test: ["CMD", "vips", "--endpoint", "http://127.0.0.1:50051", "health"]
      interval: 10s
      timeout: 3s
      start_period: 30s
      retries: 3
    restart: unless-stopped

volumes:
  vips-rigs:
