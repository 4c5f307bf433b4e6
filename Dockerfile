# Builds tessera-server and tessera-worker (release; the command line's benchmark
# crates are not needed for them) and ships them on a slim base.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p tessera-server -p tessera-worker

FROM debian:bookworm-slim
# Trusted roots, for TLS to a PostgreSQL store (`sslmode=require`).
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* && useradd --create-home tessera
COPY --from=build /src/target/release/tessera-server /src/target/release/tessera-worker /usr/local/bin/
USER tessera
WORKDIR /home/tessera
EXPOSE 8080
# Listening beyond the container's loopback needs TESSERA_TOKEN and TESSERA_WORKER_TOKEN
# (the server refuses to start without them and says so); docker-compose.yml passes both.
CMD ["tessera-server", "--listen", "0.0.0.0:8080", "--data", "/data"]
