# The quickstart's model: configs/quickstart.yaml (the paper's recipe at toy size) with the
# geometry path on top; `cadrecon quickstart` trains the two together. Each choice is a lever
# measured in benchmarks/results/geometry.md (ablations/beyond/geometry.yaml adds them one by
# one to the paper's recipe); configs/full.yaml, the paper's model, uses none of them.
#   cadrecon fit -c configs/quickstart.yaml -c configs/quickstart_geometry.yaml
model:
  # full tuning: LoRA freezes the patch embedding, norms and LayerScale, and the prior's blocks
  # add only 4-6% to their input, so under LoRA the aggregator sees a nearly fixed projection
  finetune: full
  # the camera loss on what the pixels say (the patches), not on the camera slot, which holds
  # the encoder's own input
  camera_decoder_input: patches
  # cameras that reach the program: each patch's ray and the rig (look-at point, distance) in
  # the program's frame, where the part's position and size are (the orbit frames them out of
  # the pixels: benchmarks/results/probe_features.md)
  camera_rays: true
  camera_rays_kwargs:
    reference_frame: world
  # views kept spatial: the decoder attends to every view's 8 x 8 patch grid, not one pooled
  # vector (a pooled vector loses the part's proportions: probe_features.md)
  aggregator: tokens
  aggregator_kwargs: {}
  losses:
    # beside the Gaussian-target cross-entropy, the expected-code L1 pulls a spread or bimodal
    # prediction to the target (the cross-entropy pays the same for a miss by 2 codes as by 200)
    - {name: cad, weight: 1.0, init_args: {args_weight: 2.0, args_sigma: 1.0, args_l1_weight: 5.0}}
    - {name: camera, weight: 1.0}
  # the program memory: the decoder reads the training program whose views look most like the
  # input's (a sample never gets its own in training) and copies or edits it; on the harness of
  # benchmarks/results/geometry.md it took the median CD from retrieval's 0.163 to 0.096
  program_memory: true
  # render-and-compare at test and predict time: the decoder's program and the memory's 8 nearest
  # training programs, each moved onto the box the input's silhouettes carve from its cameras, are
  # rendered at those cameras; of those whose silhouettes overlap the input's within 0.05 of the
  # best, the one the decoder finds most probable is kept, placed. On the harness it took the
  # median CD from 0.094 to 0.012 and the IoU from 0.315 to 0.607, retrieval's being 0.163 and
  # 0.533 (benchmarks/results/geometry.md, "Render-and-compare"). same_commands: the memory's 4
  # nearest programs of the decoder's command sequence join the candidates and, within the margin,
  # are kept first: on the 68 validation models ACC_cmd 0.458 -> 0.499 at the same IoU (0.619);
  # 8 and 16 gain more ACC_cmd and lose IoU (geometry.md, "The decoder's commands")
  verifier: silhouette
  verifier_kwargs: {retrieved: 8, same_commands: 4, margin: 0.05}
