# Paper Table "number of input views" (tab:multi_view) and its figure: one model trained on 2..8
# random views per sample, tested with 1..8 views (chosen by the config's selection, GAD).
# Seven of the eight rows are test runs of the 8-view row's checkpoint.
#   cadrecon sweep ablations/views.yaml -o runs/ablations
base:
  paper: ../configs/full.yaml
  quickstart: ../configs/quickstart.yaml
table:
  title: Performance under different numbers of input views
  paper_label: tab:multi_view
  transpose: true  # as in the paper: metrics as rows, view counts as columns
  columns: [acc_cmd, acc_param, cd_mean, cd_median]
  plot: {x_label: Number of input views}
  rows:
    - {label: "1", variant: views_1, paper: {acc_cmd: 0.7854, acc_param: 0.6714, cd_mean: 0.1482, cd_median: 0.0297}}
    - {label: "2", variant: views_2, paper: {acc_cmd: 0.8057, acc_param: 0.6937, cd_mean: 0.0921, cd_median: 0.0105}}
    - {label: "3", variant: views_3, paper: {acc_cmd: 0.8138, acc_param: 0.7022, cd_mean: 0.0761, cd_median: 0.0079}}
    - {label: "4", variant: views_4, paper: {acc_cmd: 0.8167, acc_param: 0.7046, cd_mean: 0.0704, cd_median: 0.0073}}
    - {label: "5", variant: views_5, paper: {acc_cmd: 0.8191, acc_param: 0.7066, cd_mean: 0.0691, cd_median: 0.0069}}
    - {label: "6", variant: views_6, paper: {acc_cmd: 0.8203, acc_param: 0.7083, cd_mean: 0.0694, cd_median: 0.0069}}
    - {label: "7", variant: views_7, paper: {acc_cmd: 0.8210, acc_param: 0.7096, cd_mean: 0.0684, cd_median: 0.0067}}
    - {label: "8", variant: views_8, paper: {acc_cmd: 0.8213, acc_param: 0.7104, cd_mean: 0.0670, cd_median: 0.0062}}
variants:
  views_8:
    train: {data.train_views: [2, 8]}
    test: {data.eval_views: 8}
  views_1: {checkpoint_from: views_8, test: {data.eval_views: 1}}
  views_2: {checkpoint_from: views_8, test: {data.eval_views: 2}}
  views_3: {checkpoint_from: views_8, test: {data.eval_views: 3}}
  views_4: {checkpoint_from: views_8, test: {data.eval_views: 4}}
  views_5: {checkpoint_from: views_8, test: {data.eval_views: 5}}
  views_6: {checkpoint_from: views_8, test: {data.eval_views: 6}}
  views_7: {checkpoint_from: views_8, test: {data.eval_views: 7}}
gallery: views_8
