# Applied on top of configs/quickstart.yaml in tests: the same pipeline at the smallest sizes
# that still exercise every part (56 px views -> 4x4 patches, one block of each attention).
trainer:
  max_steps: 4
  log_every_n_steps: 1
  check_val_every_n_epoch: 1
  enable_progress_bar: false
model:
  # a backbone this small has no shipped prior: it starts from random weights
  backbone_checkpoint: null
  backbone_kwargs:
    img_size: 56
    patch_embed: conv
    embed_dim: 32
    depth: 1
    num_heads: 2
    gradient_checkpointing: false
  camera_encoder_kwargs:
    depth: 1
    num_heads: 2
  camera_decoder_kwargs:
    hidden_dim: 32
  aggregator_kwargs:
    channels: [32]
  latent_dim: 32
  decoder_kwargs:
    d_model: 32
    num_layers: 1
    num_heads: 2
    dim_feedforward: 64
    dropout: 0.1
  beam_size: 2
  eval_workers: 1
data:
  batch_size: 2
  num_workers: 0
  image_size: 56
  eval_views: 3
  train_views: [2, 4]
