# The starting point of the quickstart's model (cadrecon/priors/quickstart_model.pt): the
# quickstart's recipe trained longer, on 3,000 programs of another synthetic stream (seed 1,
# disjoint from the quickstart's seed-0 benchmark) so that the quickstart's test split stays
# unseen. The quickstart's 20 minutes on 2 cores are too few steps for this model to learn the
# programs from scratch (benchmarks/results/geometry.md); this run is the compute it lacks.
#   cadrecon data build --source synth -n 3000 --seed 1 --preset quickstart --views 36 --size 112 \
#     --split-fractions 0.95 0.05 0 --workers 2 -o runs/quickstart_init/shards
#   cadrecon fit -c configs/quickstart.yaml -c configs/quickstart_init.yaml
#   cadrecon export-model runs/quickstart_init/train/checkpoints/last.ckpt cadrecon/priors/quickstart_model.pt
trainer:
  max_steps: 5000
  # a guard on this 2-core machine; the cosine schedule is laid out over max_steps
  max_time: "00:01:25:00"
  check_val_every_n_epoch: 4
  default_root_dir: runs/quickstart_init/train
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/quickstart_init/train
        name: csv
model:
  init_checkpoint: null
data:
  root: runs/quickstart_init/shards
