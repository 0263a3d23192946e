# cadrecon on a GPU server with the NVIDIA container toolkit. Every service runs in /work, where
# three host folders beside this file are mounted, so the configs' relative paths land in them:
#   ./data         DeepCAD sources (data/deepcad/cad_json, train_val_test_split.json), shards (data/shards),
#                  your own photos or videos to reconstruct
#   ./checkpoints  the official VGGT weights (checkpoints/vggt/model.pt)
#   ./runs         training logs and checkpoints (runs/full), test metrics, reconstructions
#
#   docker-compose build
#   docker-compose run --rm shards        # DeepCAD -> 36 posed 518 px views per model -> data/shards
#   docker-compose run --rm train         # the paper's setting: configs/full.yaml, 4 GPUs, DDP
#   docker-compose run --rm evaluate      # the best checkpoint on the test split -> runs/full/.../test_metrics.json
#   docker-compose run --rm train sweep /opt/cadrecon/ablations/aggregator.yaml -o runs/sweeps --shards data/shards
#                                         # one paper table's variants (offline servers: add --config F, F holding
#                                         # model: {backbone_checkpoint: checkpoints/vggt/model.pt})
#   docker-compose run --rm report        # the paper's tables from runs/sweeps -> runs/report (md, html, json)
#   docker-compose run --rm reconstruct --ckpt runs/full/checkpoints/best.ckpt --images data/photos/bracket -o runs/bracket
#
# GPU reservations name the driver capabilities the containers need: compute and utility for CUDA,
# graphics for EGL rendering. Docker's NVIDIA device driver sets NVIDIA_DRIVER_CAPABILITIES from
# this list, so a list of only [gpu, graphics] would leave the containers without CUDA.
x-cadrecon: &cadrecon
  build: .
  image: cadrecon:latest
  shm_size: "16gb"  # DataLoader workers share batches through /dev/shm
  environment:
    WANDB_MODE: ${WANDB_MODE:-offline}
    WANDB_API_KEY: ${WANDB_API_KEY:-}
  volumes:
    - ./data:/work/data
    - ./checkpoints:/work/checkpoints
    - ./runs:/work/runs

x-one-gpu: &one-gpu
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: 1
          capabilities: [gpu, compute, utility, graphics]

services:
  shards:
    <<: *cadrecon
    command: ["data", "build", "--source", "deepcad", "--root", "data/deepcad/cad_json",
              "--split-file", "data/deepcad/train_val_test_split.json",
              "--views", "36", "--size", "518", "--workers", "16", "-o", "data/shards"]
    deploy: *one-gpu

  train:
    <<: *cadrecon
    command: ["fit", "-c", "/opt/cadrecon/configs/full.yaml", "--data.root=data/shards",
              "--model.backbone_checkpoint=checkpoints/vggt/model.pt",
              "--checkpoint.dirpath=runs/full/checkpoints"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 4
              capabilities: [gpu, compute, utility, graphics]

  evaluate:
    <<: *cadrecon
    command: ["test", "-c", "/opt/cadrecon/configs/full.yaml", "--data.root=data/shards",
              "--model.backbone_checkpoint=null", "--trainer.devices=1",
              "--ckpt_path=runs/full/checkpoints/best.ckpt"]
    deploy: *one-gpu

  report:  # its gallery runs a swept model on a few test samples: one GPU
    <<: *cadrecon
    command: ["report", "runs/sweeps", "-o", "runs/report", "--paper"]
    deploy: *one-gpu

  reconstruct:
    <<: *cadrecon
    entrypoint: ["cadrecon", "reconstruct"]
    command: ["--help"]
    deploy: *one-gpu
