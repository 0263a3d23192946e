# Paper Table "aggregator" (tab:ablation_aggregator): the cross-view context aggregator
# (attention over views) against channel-wise max and mean pooling of the same view features.
#   cadrecon sweep ablations/aggregator.yaml -o runs/ablations
base:
  paper: ../configs/full.yaml
  quickstart: ../configs/quickstart.yaml
table:
  title: Ablation study of feature aggregation strategies
  paper_label: tab:ablation_aggregator
  columns: [acc_cmd, acc_param, cd_mean, cd_median, invalid_ratio]
  rows:
    - label: w/ Maxpool
      variant: max
      paper: {acc_cmd: 0.7598, acc_param: 0.6596, cd_mean: 0.1653, cd_median: 0.0386, invalid_ratio: 0.3631}
    - label: w/ Meanpool
      variant: mean
      paper: {acc_cmd: 0.7626, acc_param: 0.6580, cd_mean: 0.1699, cd_median: 0.0353, invalid_ratio: 0.3710}
    - label: w/ Cross-View Context Aggregator
      variant: attention
      paper: {acc_cmd: 0.8213, acc_param: 0.7104, cd_mean: 0.0670, cd_median: 0.0062, invalid_ratio: 0.3020}
variants:
  max:
    train: {model.aggregator: max}
  mean:
    train: {model.aggregator: mean}
  attention:
    train: {model.aggregator: attention}
# the paper's figure of view weights: the attention aggregator's
gallery: attention
