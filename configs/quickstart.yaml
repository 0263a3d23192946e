# The CPU quickstart: the paper's recipe at toy size on the synthetic benchmark (`cadrecon
# quickstart` builds it). Same code path as configs/full.yaml; sizes differ (a 2-layer
# VGGT-style backbone, 64 wide, conv patch embed, initialised from cadrecon's own geometric
# prior, cadrecon:quickstart, made by `cadrecon pretrain -c configs/pretrain.yaml`; 112 px
# views; a small decoder), and two choices for a model trained for minutes, both marked below:
# Gaussian argument targets, buildable decoding.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 1200
  max_epochs: -1
  val_check_interval: 1.0
  check_val_every_n_epoch: 5
  gradient_clip_val: 1.0
  log_every_n_steps: 20
  num_sanity_val_steps: 0
  enable_model_summary: false
  default_root_dir: runs/quickstart/train
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/quickstart/train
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
  # the shipped prior (cadrecon/priors/quickstart.pt; its provenance in quickstart.json)
  backbone_checkpoint: cadrecon:quickstart
  finetune: lora
  lora_rank: 8
  camera_input: true
  camera_decoder: true
  camera_encoder_kwargs:
    depth: 1
    num_heads: 4
  camera_decoder_kwargs:
    hidden_dim: 64
  aggregator: attention
  aggregator_kwargs:
    channels: [64]
  latent_dim: 128
  decoder_kwargs:
    d_model: 128
    num_layers: 2
    num_heads: 4
    dim_feedforward: 256
    dropout: 0.0
  losses:
    # Gaussian targets (sigma 1 code) for the ordinal arguments: a toy model trained for minutes
    # learns where codes are close; configs/full.yaml keeps the paper's one-hot cross-entropy
    - {name: cad, weight: 1.0, init_args: {args_weight: 2.0, args_sigma: 1.0}}
    - {name: camera, weight: 1.0}
  lr: 0.001
  scheduler: cosine
  warmup_steps: 50
  constrained_decoding: true
  # 8 chosen on the validation split (68 models, cadrecon quickstart's own checkpoint): with
  # choose_buildable, invalid 0% at beam 4, 8 and 16; one valid solid for 24 / 30 / 38 models
  # (the rest are invalid B-Reps that still sample); ACC_param 0.630 / 0.619 / 0.619
  beam_size: 8
  choose_buildable: true  # test/predict: the beam's most probable program that is a valid solid
  eval_geometry: true
  protocols: [deepcad, cadrille]  # DeepCAD's CD / invalid ratio and cadrille's IoU / unit-cube CD / IR
  eval_workers: 2
data:
  root: runs/quickstart/shards
  batch_size: 16
  num_workers: 1
  image_size: 112
  train_views: [2, 8]
  eval_views: 8
  selection: gad
  use_cameras: true
