# cadrecon on a GPU server. The base image brings CUDA torch; Mesa + glvnd give EGL, and the
# NVIDIA container toolkit mounts the NVIDIA EGL driver when NVIDIA_DRIVER_CAPABILITIES
# includes "graphics", so the `egl` renderer runs on the GPU chosen by LOCAL_RANK.
FROM pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    WANDB_MODE=offline
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libglvnd0 libglu1-mesa \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/cadrecon
COPY pyproject.toml README.md ./
COPY cadrecon ./cadrecon
COPY configs ./configs
COPY ablations ./ablations
# torch is already in the image; the package accepts any torch 2.x
RUN python -m pip install --no-cache-dir -e .

ENTRYPOINT ["cadrecon"]
CMD ["--help"]
