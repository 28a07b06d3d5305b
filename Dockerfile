# Builds the one `dyad` binary for compose.yaml (every role is a subcommand of it).
FROM rust:1.95-slim AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bin dyad

FROM debian:bookworm-slim
COPY --from=build /src/target/release/dyad /usr/local/bin/dyad
COPY config /etc/dyad/config
WORKDIR /etc/dyad
CMD ["dyad", "--help"]
