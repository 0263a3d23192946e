# cadrecon on a GPU server (docker-compose.yml runs its services).
#
# The base image brings CUDA torch, at the package's floor (torch>=2.6, where torch.load defaults to
# weights_only=True), so pip keeps it. Mesa and
# glvnd give the EGL loader; with NVIDIA_DRIVER_CAPABILITIES including "graphics" the NVIDIA
# container toolkit mounts the NVIDIA EGL driver and its glvnd vendor file, so the `egl` renderer
# runs on the GPU its process's LOCAL_RANK names (Mesa's software EGL device stays as fallback).
FROM pytorch/pytorch:2.6.0-cuda12.4-cudnn9-runtime

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    WANDB_MODE=offline
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libglvnd0 libglu1-mesa \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/cadrecon
# Dependencies first, in their own layer: a code change does not reinstall cadquery and friends.
# The editable install maps the package to /opt/cadrecon/cadrecon, which the next COPY fills.
COPY pyproject.toml README.md ./
RUN mkdir cadrecon && touch cadrecon/__init__.py \
    && python -m pip install --no-cache-dir -e . \
    && rm -r cadrecon
COPY . .

# Relative paths of the configs (data/shards, runs/..., checkpoints/...) land in the volumes
# docker-compose.yml mounts here.
WORKDIR /work
ENTRYPOINT ["cadrecon"]
CMD ["--help"]
