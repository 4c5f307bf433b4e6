# The farm in containers: one server (its store in a volume, no local workers) and a
# worker service to multiply: `docker compose up --scale worker=4`.
# The same binaries and flags as the local setup that the tests exercise.
services:
  server:
    build: .
    image: tessera:latest
    command: ["tessera-server", "--listen", "0.0.0.0:8080", "--data", "/data", "--workers", "0"]
    environment:
      RUST_LOG: info
    ports:
      - "8080:8080"
    volumes:
      - tessera-data:/data
    healthcheck:
      test: ["CMD", "tessera-server", "--listen", "0.0.0.0:8080", "--probe"]
      interval: 10s
      timeout: 5s
      retries: 3

  worker:
    image: tessera:latest
    command: ["tessera-worker", "--server", "http://server:8080", "--cache", "/tmp/tessera-cache"]
    environment:
      RUST_LOG: info
    depends_on:
      - server
    restart: unless-stopped

volumes:
  tessera-data:
