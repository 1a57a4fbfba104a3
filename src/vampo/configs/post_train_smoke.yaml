# vampo post-train --preset smoke: the toy denoiser on synthetic latents; seconds on 2 CPU cores (CI, torchrun test).
policy: toy
cpu_threads: 1  # the toy model is fastest on one thread (and immune to OpenMP stalls on shared cores)
eval_size: 8
toy:
  frames: 4
  channels: 2
  size: 8
  dataset_size: 32
  pretrain_steps: 60
grpo:
  group_size: 4
  batch_size: 2
  num_steps: 8
  sigma_max: 80.0
  lr: 3.0e-4
  grad_clip: 1.0
fit:
  steps: 4
  eval_every: 2
  checkpoint_every: 2
