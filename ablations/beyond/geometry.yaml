# Beyond the paper: the levers of the quickstart's geometry path, each alone and together
# (benchmarks/results/geometry.md). The base is configs/quickstart.yaml, which is the path with
# every lever on; each variant turns levers back off. The paper-faithful pooled model is the
# "pooled" row (the quickstart before the geometry path: attention pooling of one vector per
# view, LoRA on the prior, the camera-slot token only, cross-entropy on Gaussian targets).
# Quickstart scale only: at paper scale configs/full.yaml is the paper's model.
#   cadrecon sweep ablations/beyond/geometry.yaml --scale quickstart --shards SHARDS -o runs/geometry
base:
  quickstart: ../../configs/quickstart.yaml
table:
  title: The geometry path's levers (quickstart scale)
  columns: [acc_cmd, acc_param, cd_median, cd_median_ci_low, cd_median_ci_high, cadrille_iou_mean, invalid_ratio, acc_ext_trans]
  rows:
    - label: pooled (one vector per view, LoRA, camera-slot token)
      variant: pooled
    - label: + views kept spatial (tokens)
      variant: spatial
    - label: + camera rays and rig token
      variant: spatial_rays
    - label: + full tuning
      variant: spatial_rays_full
    - label: + camera loss on the patches, expected-code L1 (configs/quickstart.yaml)
      variant: geometry
variants:
  pooled:
    train: &pooled
      model.aggregator: attention
      model.aggregator_kwargs: {channels: [64]}
      model.camera_rays: false
      model.camera_decoder_input: camera_slot
      model.finetune: lora
      model.lora_rank: 8
      model.losses:
        - {name: cad, weight: 1.0, init_args: {args_weight: 2.0, args_sigma: 1.0}}
        - {name: camera, weight: 1.0}
  spatial:
    train:
      <<: *pooled
      model.aggregator: tokens
      model.aggregator_kwargs: {}
  spatial_rays:
    train:
      <<: *pooled
      model.aggregator: tokens
      model.aggregator_kwargs: {}
      model.camera_rays: true
  spatial_rays_full:
    train:
      <<: *pooled
      model.aggregator: tokens
      model.aggregator_kwargs: {}
      model.camera_rays: true
      model.finetune: full
  geometry:
    train: {}
gallery: geometry
