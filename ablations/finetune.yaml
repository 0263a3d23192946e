# Paper Table "SFT vs LoRA" (tab:lora_vs_sft): full fine-tuning of the geometric multi-view
# encoder against LoRA, everything else the paper's setting; plus the two rows that say what the
# pretrained prior itself is worth: the same architecture trained from scratch, and the prior
# frozen. The prior is the base config's model.backbone_checkpoint: VGGT-1B in configs/full.yaml,
# cadrecon's own geometric prior (`cadrecon pretrain`, shipped as cadrecon:quickstart) in
# configs/quickstart.yaml; the LoRA rank is the base config's (32 at paper scale).
#   cadrecon sweep ablations/finetune.yaml -o runs/ablations
base:
  paper: ../configs/full.yaml
  quickstart: ../configs/quickstart.yaml
table:
  title: Comparison of full fine-tuning (SFT) and LoRA-based tuning
  paper_label: tab:lora_vs_sft
  # Params (M): trainable parameters of the whole model (backbone adapters or backbone, camera
  # encoder/decoder, aggregator, decoder), counted from the resolved config.
  columns: [acc_cmd, acc_param, cd_mean, cd_median, cd_median_ci_low, cd_median_ci_high, invalid_ratio,
            params_trainable]
  rows:
    - label: Scratch SFT (no prior)
      variant: scratch_sft
    - label: SFT
      variant: sft
      paper: {acc_cmd: 0.7202, acc_param: 0.5969, cd_mean: 0.2317, cd_median: 0.0929,
              invalid_ratio: 0.4014, params_trainable: 142699741}
    - label: Lora-tuned (Ours)
      variant: lora
      paper: {acc_cmd: 0.8213, acc_param: 0.7104, cd_mean: 0.0670, cd_median: 0.0062,
              invalid_ratio: 0.3020, params_trainable: 12524822}
    - label: Prior frozen
      variant: frozen
variants:
  scratch_sft:
    train: {model.finetune: full, model.backbone_checkpoint: null}
  sft:
    train: {model.finetune: full}
  lora:
    train: {model.finetune: lora}
  frozen:
    train: {model.finetune: frozen}
gallery: lora
