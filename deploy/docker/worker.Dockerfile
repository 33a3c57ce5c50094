# syntax=docker/dockerfile:1.7
# The worker image: `sgwam-worker` (plus `sgwam-trainer` and `sgwam-dataset` for jobs run by
# hand, e.g. building the teacher cache) with the libtorch they link, taken from the torch
# wheel exactly as scripts/setup.sh does for development.
#
#   # GPU nodes: torch 2.11.0 from PyPI, whose Linux x86-64 wheel is the CUDA 13.0 build
#   docker build -f deploy/docker/worker.Dockerfile -t sgwam-worker:0.1.0-cu130 .
#   # CPU dev clusters: the CPU-only wheel (a fraction of the size)
#   docker build -f deploy/docker/worker.Dockerfile -t sgwam-worker:0.1.0-cpu \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu .
#
# Built from the repository root; worker.Dockerfile.dockerignore keeps target/ and .venv out
# of the context. Pinned: base images by tag, the toolchain by its image, torch by version
# (tch 0.24.0 is built for libtorch 2.11.0), crates by Cargo.lock, compilers by Debian
# version. The CUDA driver is not in the image: the node's NVIDIA container runtime mounts it.

ARG PYTHON_IMAGE=python:3.12.11-slim-bookworm
ARG RUST_IMAGE=rust:1.95.0-slim-bookworm
ARG RUNTIME_IMAGE=debian:12.11-slim

# Stage 1: libtorch, by pip-installing the torch wheel into a plain directory. The CUDA
# build's libraries come as nvidia-* wheels beside torch (/opt/torch/nvidia); the CPU build
# has none, so the directory is made empty for the COPY below.
FROM ${PYTHON_IMAGE} AS torch
ARG TORCH_VERSION=2.11.0
ARG TORCH_INDEX_URL=https://pypi.org/simple
RUN pip install --no-cache-dir --target /opt/torch \
        --index-url "${TORCH_INDEX_URL}" --extra-index-url https://pypi.org/simple \
        "torch==${TORCH_VERSION}" \
    && PYTHONPATH=/opt/torch python -c "import torch; print('torch', torch.__version__); \
assert torch.__version__.startswith('${TORCH_VERSION}')" \
    && mkdir -p /opt/torch/nvidia

# Stage 2: the binaries, linked against that libtorch.
FROM ${RUST_IMAGE} AS build
# torch-sys compiles a C++ shim over libtorch; aws-lc (the S3 client's TLS) wants cmake.
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++=4:12.2.0-3 cmake=3.25.1-1 pkg-config=1.8.1-1 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=torch /opt/torch /opt/torch
# torch-sys reads LIBTORCH (it wins over .cargo/config.toml's development default); the
# build scripts add an rpath to /opt/torch/torch/lib, the same path as in the runtime image.
ENV LIBTORCH=/opt/torch/torch
WORKDIR /src
COPY . .
# Object-store backends (crate features of sgwam-dataset): stores, teacher caches, checkpoints
# and exported policies on s3://.
ARG CARGO_FEATURES=sgwam-dataset/s3
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p sgwam-worker -p sgwam-trainer -p sgwam-dataset \
        --features "${CARGO_FEATURES}" \
    && install -m 0755 -D -t /out \
        target/release/sgwam-worker target/release/sgwam-trainer target/release/sgwam-dataset

# Stage 3: the binaries and libtorch's shared libraries only (no Python, no compilers).
FROM ${RUNTIME_IMAGE}
# The trust store for object stores over HTTPS: unpinned on purpose, so a rebuild picks up
# Debian's updates to it.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --gid 10001 sgwam \
    && useradd --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin sgwam
COPY --from=torch /opt/torch/torch/lib /opt/torch/torch/lib
COPY --from=torch /opt/torch/nvidia /opt/torch/nvidia
COPY --from=build /out/ /usr/local/bin/
# libtorch, and the NCCL and CUDA runtime libraries that the GPU collective loads by name.
ENV LD_LIBRARY_PATH=/opt/torch/torch/lib:/opt/torch/nvidia/nccl/lib:/opt/torch/nvidia/cu13/lib \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/sgwam-worker"]
