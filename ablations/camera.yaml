# Paper Table "camera conditioning" (tab:ablation_camera): no cameras at all, cameras as encoder
# input, + the camera condition decoder (its loss), + GAD view selection. The first three rows
# are tested on randomly selected views; the last tests the third row's checkpoint on the views
# GAD selects (the paper: "replaced the deterministic view selection in the testing phase with
# random sampling while keeping the network structure, training settings, and viewpoint budget").
#   cadrecon sweep ablations/camera.yaml -o runs/ablations
base:
  paper: ../configs/full.yaml
  quickstart: ../configs/quickstart.yaml
table:
  title: Ablation study on camera conditioning
  paper_label: tab:ablation_camera
  # cd_median_ci_*: a bootstrap 95% interval of the median over the test shapes (2000 resamples)
  columns: [acc_cmd, acc_param, cd_mean, cd_median, cd_median_ci_low, cd_median_ci_high, acc_ext_trans]
  rows:
    - label: Baseline
      variant: no_camera
      paper: {acc_cmd: 0.8083, acc_param: 0.7025, cd_mean: 0.1026, cd_median: 0.0111}
    - label: + w/ camera input
      variant: camera_input
      paper: {acc_cmd: 0.8113, acc_param: 0.7025, cd_mean: 0.0742, cd_median: 0.0076}
    - label: + w/ camera output
      variant: camera_output
      paper: {acc_cmd: 0.8182, acc_param: 0.7078, cd_mean: 0.0677, cd_median: 0.0065}
    - label: + w/ GAD View Selection
      variant: gad
      paper: {acc_cmd: 0.8213, acc_param: 0.7104, cd_mean: 0.0670, cd_median: 0.0062}
variants:
  no_camera:
    # the model never sees a camera: no camera tokens (VGGT's own token), no rays (the
    # quickstart's camera_rays), no camera loss
    train: {model.camera_input: false, model.camera_rays: false, model.camera_decoder: false,
            data.use_cameras: false}
    test: {data.selection: random}
  camera_input:
    train: {model.camera_input: true, model.camera_decoder: false}
    test: {data.selection: random}
  camera_output:
    train: {model.camera_input: true, model.camera_decoder: true}
    test: {data.selection: random}
  gad:
    checkpoint_from: camera_output
    test: {data.selection: gad}
gallery: camera_output
