# Single-node pointd with its data in a named volume, with API keys on (the image sets
# POINTD_AUTH=keys). Make the first key with:
#   docker compose run --rm pointd keys create --tenant default --role admin
services:
  pointd:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8080:8080"
    environment:
      POINTD_WORKERS: "2"
      POINTD_MAX_UPLOAD_BYTES: "4294967296"
    volumes:
      - pointd-data:/data
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/v1/health"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 10s
    restart: unless-stopped
    stop_grace_period: 30s
volumes:
  pointd-data:
