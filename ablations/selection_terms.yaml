# Paper Table "view selection terms" (tab:top_level_view_ablation): the top-level weights
# (lambda_c coverage, lambda_q quality, lambda_r redundancy) of GAD's greedy objective, all tested
# on one checkpoint; the first row selects the views at random. The paper's setting
# (0.50, 0.35, 0.15) is GAD's default, so that row trains (and is the model the others test).
#   cadrecon sweep ablations/selection_terms.yaml -o runs/ablations
base:
  paper: ../configs/full.yaml
  quickstart: ../configs/quickstart.yaml
table:
  title: Ablation study of the deterministic view selection terms
  paper_label: tab:top_level_view_ablation
  columns:
    - {text: lambda_c, label: "λc"}
    - {text: lambda_q, label: "λq"}
    - {text: lambda_r, label: "λr"}
    - acc_cmd
    - acc_param
    - invalid_ratio
    - {metric: cd_mean, decimals: 5}
    - {metric: cd_median, decimals: 5}
  rows:
    - label: random views
      variant: random_views
      text: {lambda_c: "-", lambda_q: "-", lambda_r: "-"}
      paper: {acc_cmd: 0.8190, acc_param: 0.7090, invalid_ratio: 0.3027, cd_mean: 0.06786, cd_median: 0.00641}
    - label: coverage
      variant: coverage
      text: {lambda_c: "1.00", lambda_q: "0.00", lambda_r: "0.00"}
      paper: {acc_cmd: 0.8198, acc_param: 0.7085, invalid_ratio: 0.3024, cd_mean: 0.06505, cd_median: 0.00619}
    - label: quality
      variant: quality
      text: {lambda_c: "0.00", lambda_q: "1.00", lambda_r: "0.00"}
      paper: {acc_cmd: 0.8177, acc_param: 0.7060, invalid_ratio: 0.3029, cd_mean: 0.07516, cd_median: 0.00726}
    - label: coverage + quality
      variant: coverage_quality
      text: {lambda_c: "0.60", lambda_q: "0.40", lambda_r: "0.00"}
      paper: {acc_cmd: 0.8205, acc_param: 0.7095, invalid_ratio: 0.3035, cd_mean: 0.06603, cd_median: 0.00621}
    - label: coverage + redundancy
      variant: coverage_redundancy
      text: {lambda_c: "0.75", lambda_q: "0.00", lambda_r: "0.25"}
      paper: {acc_cmd: 0.8202, acc_param: 0.7098, invalid_ratio: 0.3022, cd_mean: 0.06509, cd_median: 0.00618}
    - label: quality + redundancy
      variant: quality_redundancy
      text: {lambda_c: "0.00", lambda_q: "0.75", lambda_r: "0.25"}
      paper: {acc_cmd: 0.8201, acc_param: 0.7082, invalid_ratio: 0.3025, cd_mean: 0.07337, cd_median: 0.00684}
    - label: all terms (Ours)
      variant: gad_paper
      text: {lambda_c: "0.50", lambda_q: "0.35", lambda_r: "0.15"}
      paper: {acc_cmd: 0.8213, acc_param: 0.7104, invalid_ratio: 0.3020, cd_mean: 0.06695, cd_median: 0.00617}
variants:
  gad_paper:
    test: {data.selection: gad}
  random_views:
    checkpoint_from: gad_paper
    test: {data.selection: random}
  coverage:
    checkpoint_from: gad_paper
    test: {data.selection: gad, data.selection_kwargs: {lambda_c: 1.0, lambda_q: 0.0, lambda_r: 0.0}}
  quality:
    checkpoint_from: gad_paper
    test: {data.selection: gad, data.selection_kwargs: {lambda_c: 0.0, lambda_q: 1.0, lambda_r: 0.0}}
  coverage_quality:
    checkpoint_from: gad_paper
    test: {data.selection: gad, data.selection_kwargs: {lambda_c: 0.6, lambda_q: 0.4, lambda_r: 0.0}}
  coverage_redundancy:
    checkpoint_from: gad_paper
    test: {data.selection: gad, data.selection_kwargs: {lambda_c: 0.75, lambda_q: 0.0, lambda_r: 0.25}}
  quality_redundancy:
    checkpoint_from: gad_paper
    test: {data.selection: gad, data.selection_kwargs: {lambda_c: 0.0, lambda_q: 0.75, lambda_r: 0.25}}
gallery: gad_paper
