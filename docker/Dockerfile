# Multi-stage build: compile in the Rust image, run as an unprivileged user on a slim base.
FROM rust:1.95-bookworm AS build
# The qhull crate compiles Qhull from source and generates its bindings with bindgen (libclang).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libclang-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY migrations ./migrations
COPY benches ./benches
RUN cargo build --release --locked --bin pointd

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin pointd \
 && mkdir -p /data && chown pointd:pointd /data
COPY --from=build /src/target/release/pointd /usr/local/bin/pointd
USER pointd
VOLUME ["/data"]
# Listening beyond loopback needs keys: make them with `docker compose run --rm pointd keys create`.
ENV POINTD_BIND=0.0.0.0:8080 \
    POINTD_AUTH=keys \
    POINTD_DATA_DIR=/data \
    POINTD_LOG=info
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=10s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/v1/health || exit 1
ENTRYPOINT ["pointd"]
CMD ["serve"]
