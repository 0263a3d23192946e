# Services for a GPU server. Volumes: ./data (shards, DeepCAD sources), ./checkpoints
# (VGGT weights and trained models), ./runs (logs, metrics, reports).
#   docker-compose run --rm shards          # build the benchmark shards
#   docker-compose run --rm train           # the paper's setting: 4 GPUs, DDP
#   docker-compose run --rm evaluate        # test + report
#   docker-compose run --rm reconstruct --images /data/in/*.png --ckpt /checkpoints/best.ckpt -o /runs/recon
x-cadrecon: &cadrecon
  build: .
  image: cadrecon:latest
  shm_size: "16gb"
  environment:
    WANDB_MODE: ${WANDB_MODE:-offline}
    WANDB_API_KEY: ${WANDB_API_KEY:-}
    NVIDIA_DRIVER_CAPABILITIES: compute,utility,graphics
  volumes:
    - ./data:/data
    - ./checkpoints:/checkpoints
    - ./runs:/runs

services:
  shards:
    <<: *cadrecon
    command: ["data", "build", "--source", "deepcad", "--root", "/data/deepcad/cad_json",
              "--split-file", "/data/deepcad/train_val_test_split.json",
              "--views", "36", "--size", "518", "--workers", "16", "-o", "/data/shards"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu, graphics]

  train:
    <<: *cadrecon
    command: ["fit", "-c", "/opt/cadrecon/configs/full.yaml",
              "--data.root=/data/shards", "--trainer.default_root_dir=/runs/full",
              "--model.backbone_checkpoint=/checkpoints/vggt/model.pt"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 4
              capabilities: [gpu, graphics]

  evaluate:
    <<: *cadrecon
    entrypoint: ["bash", "-c"]
    command: ["cadrecon test -c /opt/cadrecon/configs/full.yaml --data.root=/data/shards --trainer.devices=1 --trainer.default_root_dir=/runs/full --ckpt_path=/runs/full/checkpoints/best.ckpt && cadrecon report /runs/full -o /runs/report"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  reconstruct:
    <<: *cadrecon
    command: ["reconstruct", "--help"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu, graphics]
