# The starting point of the quickstart's model (cadrecon/priors/quickstart_model.pt): the
# quickstart's model (quickstart.yaml + quickstart_geometry.yaml) trained longer, on 3,000
# programs of another synthetic stream (seed 1; the quickstart's benchmark is seed 0), so the
# quickstart's test split stays unseen. Two cores in the quickstart's 20 minutes give this model
# too few steps to learn the programs (benchmarks/results/geometry.md); this run is the compute
# it lacks. The three commands that remake it (about 75 minutes on the 2-core machine):
#   cadrecon data build --source synth -n 3000 --seed 1 --preset quickstart --views 36 --size 112 \
#     --split-fractions 0.95 0.05 0 --workers 2 -o runs/quickstart_init/shards
#   cadrecon fit -c configs/quickstart.yaml -c configs/quickstart_geometry.yaml -c configs/quickstart_init.yaml
#   python -c "import torch, sys; c = torch.load(sys.argv[1], weights_only=True); \
#     torch.save({'state_dict': c['state_dict']}, sys.argv[2])" \
#     runs/quickstart_init/train/checkpoints/last.ckpt cadrecon/priors/quickstart_model.pt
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
  # the shipped starting point predates the program memory: it is the geometry path without it
  # (the quickstart's copy head starts from its initialisation, which copies)
  program_memory: false
data:
  root: runs/quickstart_init/shards
