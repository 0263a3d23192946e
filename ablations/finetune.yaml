# Paper Table "SFT vs LoRA" (tab:lora_vs_sft): full fine-tuning of the geometric multi-view
# encoder against LoRA (rank 32), everything else the paper's setting.
#   cadrecon sweep ablations/finetune.yaml -o runs/ablations
base:
  paper: ../configs/full.yaml
  quickstart: ../configs/quickstart.yaml
table:
  title: Comparison of full fine-tuning (SFT) and LoRA-based tuning
  paper_label: tab:lora_vs_sft
  # Params (M): trainable parameters of the whole model (backbone adapters or backbone, camera
  # encoder/decoder, aggregator, decoder), counted from the resolved config.
  columns: [acc_cmd, acc_param, cd_mean, cd_median, invalid_ratio, params_trainable]
  rows:
    - label: SFT
      variant: sft
      paper: {acc_cmd: 0.7202, acc_param: 0.5969, cd_mean: 0.2317, cd_median: 0.0929,
              invalid_ratio: 0.4014, params_trainable: 142699741}
    - label: Lora-tuned (Ours)
      variant: lora
      paper: {acc_cmd: 0.8213, acc_param: 0.7104, cd_mean: 0.0670, cd_median: 0.0062,
              invalid_ratio: 0.3020, params_trainable: 12524822}
variants:
  sft:
    train: {model.finetune: full}
  lora:
    train: {model.finetune: lora, model.lora_rank: 32}
gallery: lora
