# Builds tessera-server and tessera-worker (release; the command line's benchmark
# crates are not needed for them) and ships them on a slim base.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p tessera-server -p tessera-worker

FROM debian:bookworm-slim
RUN useradd --create-home tessera
COPY --from=build /src/target/release/tessera-server /src/target/release/tessera-worker /usr/local/bin/
USER tessera
WORKDIR /home/tessera
EXPOSE 8080
CMD ["tessera-server", "--listen", "0.0.0.0:8080", "--data", "/data"]
