# Geometric pretraining of the quickstart's backbone (`cadrecon pretrain -c configs/pretrain.yaml`):
# VGGT's objectives (cameras relative to the first view, confidence-weighted depth with its
# gradient term) on synthetic programs of the default preset, disjoint from the quickstart's
# (seed 1, not 0), built with depth maps:
#   cadrecon data build --source synth -n 2000 --seed 1 --views 36 --size 112 --depth \
#       --split-fractions 0.95 0.05 0.0 -o runs/pretrain/shards
# The backbone arguments must equal configs/quickstart.yaml's, which loads the result
# (runs/pretrain/prior.pt, shipped as cadrecon/assets/prior_quickstart.pt) strictly.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 3000
  max_epochs: -1
  val_check_interval: 1.0
  check_val_every_n_epoch: 1
  gradient_clip_val: 1.0
  log_every_n_steps: 20
  num_sanity_val_steps: 0
  enable_model_summary: false
  default_root_dir: runs/pretrain
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/pretrain
        name: csv
model:
  backbone: vggt
  backbone_kwargs:
    img_size: 112
    patch_embed: conv
    embed_dim: 64
    depth: 2
    num_heads: 4
    gradient_checkpointing: false
  camera_head_kwargs:
    hidden_dim: 64
  depth_head_kwargs:
    layers: [0, 1]
    features: 64
  losses:
    - {name: camera, weight: 1.0}
    - {name: depth, weight: 1.0}
  lr: 0.001
  weight_decay: 0.05
  warmup_steps: 150
data:
  root: runs/pretrain/shards
  batch_size: 8
  num_workers: 1
  image_size: 112
  # 2-4 views (VGGT trains on 2-24): a quarter of the quickstart's step cost, so the prior is
  # made on the 2-core machine in under an hour
  train_views: [2, 4]
  eval_views: 8
  selection: uniform
  use_cameras: false
