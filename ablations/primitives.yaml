# Paper Table "primitive recognition and extrusion parameters" (tab:primitive_extrusion_ablation):
# the same runs as the view-selection-terms table, other metrics (exact-match accuracy per curve
# type and per extrusion parameter group, docs/formats.md §6). Swept into the same folder as that
# table, it runs nothing new.
#   cadrecon sweep ablations/primitives.yaml -o runs/ablations
variants_from: selection_terms.yaml
table:
  title: Detailed ablation results on primitive recognition and extrusion parameter prediction
  paper_label: tab:primitive_extrusion_ablation
  columns:
    - {text: lambda_c, label: "λc"}
    - {text: lambda_q, label: "λq"}
    - {text: lambda_r, label: "λr"}
    - acc_line
    - acc_arc
    - acc_circle
    - acc_ext_plane
    - acc_ext_trans
    - acc_ext_extent
  rows:
    - label: random views
      variant: random_views
      text: {lambda_c: "-", lambda_q: "-", lambda_r: "-"}
      paper: {acc_line: 0.5097, acc_arc: 0.2415, acc_circle: 0.5036, acc_ext_plane: 0.4418, acc_ext_trans: 0.2781, acc_ext_extent: 0.3925}
    - label: coverage
      variant: coverage
      text: {lambda_c: "1.00", lambda_q: "0.00", lambda_r: "0.00"}
      paper: {acc_line: 0.5105, acc_arc: 0.2422, acc_circle: 0.5046, acc_ext_plane: 0.4461, acc_ext_trans: 0.2792, acc_ext_extent: 0.3978}
    - label: quality
      variant: quality
      text: {lambda_c: "0.00", lambda_q: "1.00", lambda_r: "0.00"}
      paper: {acc_line: 0.5071, acc_arc: 0.2371, acc_circle: 0.4994, acc_ext_plane: 0.4369, acc_ext_trans: 0.2769, acc_ext_extent: 0.3895}
    - label: coverage + quality
      variant: coverage_quality
      text: {lambda_c: "0.60", lambda_q: "0.40", lambda_r: "0.00"}
      paper: {acc_line: 0.5108, acc_arc: 0.2428, acc_circle: 0.5069, acc_ext_plane: 0.4465, acc_ext_trans: 0.2795, acc_ext_extent: 0.3967}
    - label: coverage + redundancy
      variant: coverage_redundancy
      text: {lambda_c: "0.75", lambda_q: "0.00", lambda_r: "0.25"}
      paper: {acc_line: 0.5112, acc_arc: 0.2425, acc_circle: 0.5046, acc_ext_plane: 0.4463, acc_ext_trans: 0.2790, acc_ext_extent: 0.3975}
    - label: quality + redundancy
      variant: quality_redundancy
      text: {lambda_c: "0.00", lambda_q: "0.75", lambda_r: "0.25"}
      paper: {acc_line: 0.5082, acc_arc: 0.2399, acc_circle: 0.5055, acc_ext_plane: 0.4424, acc_ext_trans: 0.2798, acc_ext_extent: 0.3939}
    - label: all terms (Ours)
      variant: gad_paper
      text: {lambda_c: "0.50", lambda_q: "0.35", lambda_r: "0.15"}
      paper: {acc_line: 0.5111, acc_arc: 0.2434, acc_circle: 0.5071, acc_ext_plane: 0.4470, acc_ext_trans: 0.2802, acc_ext_extent: 0.3962}
