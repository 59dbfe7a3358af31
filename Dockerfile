# vlngpt container images, two targets of one file:
#   runtime (default): `vlngpt` with the libtorch 2.15.0 it was built against (from the same
#                      PyPI torch wheel as scripts/setup.sh, CUDA-capable), the MiniLM
#                      sentence encoder, HDF5 and a font; learner, actors, pre-training.
#   replay:            `vlngpt-replay` alone, which links no libtorch: the replay shards.
# Both run as the non-root user 10001 that the Kubernetes manifests expect.
#
#   docker build -t vlngpt:0.1.0 .                        # everything built in the image
#   docker build --target replay -t vlngpt-replay:0.1.0 .
#   scripts/image.sh build                                 # podman, from a host build
#
# The artifacts (/out) come from one of two stages, chosen by ARTIFACTS:
#   build    (default) the project's own setup (scripts/setup.sh) and a release build;
#   prebuilt the same /out layout staged from a host build by scripts/image-artifacts.sh
#            (scripts/image.sh does this, for machines that cannot pull the Rust image).
ARG ARTIFACTS=build

FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv libhdf5-dev pkg-config \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY .cargo .cargo
COPY scripts scripts
RUN bash scripts/setup.sh
COPY common common
COPY policy policy
COPY proto proto
COPY replay replay
COPY learner learner
COPY actor actor
COPY cli cli
COPY tests tests
COPY bench bench
RUN cargo build --release -p vlngpt -p vlngpt-replay \
 && bash scripts/image-artifacts.sh /out target/release

FROM scratch AS prebuilt
COPY out /out

FROM ${ARTIFACTS} AS artifacts

# The replay shard: a Debian base, the user, and one static-ish binary (glibc only).
FROM debian:bookworm-slim AS replay
RUN groupadd --gid 10001 vlngpt \
 && useradd --uid 10001 --gid 10001 --home-dir /var/lib/vlngpt --create-home --shell /usr/sbin/nologin vlngpt
COPY --from=artifacts /out/bin/vlngpt-replay /usr/local/bin/vlngpt-replay
USER 10001:10001
WORKDIR /var/lib/vlngpt
ENTRYPOINT ["vlngpt-replay"]
CMD ["--help"]

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends libhdf5-103-1 fonts-dejavu-core ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --gid 10001 vlngpt \
 && useradd --uid 10001 --gid 10001 --home-dir /var/lib/vlngpt --create-home --shell /usr/sbin/nologin vlngpt
COPY --from=artifacts /out/torch /opt/torch
COPY --from=artifacts /out/minilm /opt/minilm
COPY --from=artifacts /out/bin/vlngpt /usr/local/bin/vlngpt
COPY --from=artifacts /out/bin/vlngpt-replay /usr/local/bin/vlngpt-replay
ENV LD_LIBRARY_PATH=/opt/torch/site-packages/torch/lib \
    VLNGPT_MINILM_DIR=/opt/minilm \
    VLNGPT_FONT=/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf
USER 10001:10001
WORKDIR /var/lib/vlngpt
ENTRYPOINT ["vlngpt"]
CMD ["--help"]
