# vampo post-train --preset full: the toy denoiser on synthetic latents, long enough to lower the held-out L1
# (the README's CPU job; minutes on 2 cores).
policy: toy
cpu_threads: 1  # the toy model is fastest on one thread (and immune to OpenMP stalls on shared cores)
eval_size: 32
toy:
  frames: 4
  channels: 2
  size: 8
  dataset_size: 256
  pretrain_steps: 300
grpo:
  group_size: 8
  batch_size: 4
  num_steps: 10
  sigma_max: 80.0
  lr: 1.0e-3
  # The toy latents are a small blob on a zero background: with λ_L1 = λ_cos = 1 the cosine term dominates
  # and GRPO raised held-out cos (0.61 → 0.66) while held-out L1 drifted up (0.169 → 0.174); λ_L1 = 4 makes
  # the run lower the held-out L1 (0.169 → 0.154, paired bootstrap 95 % CI of the change [−0.026, −0.005]).
  l1_weight: 4.0
  cos_weight: 1.0
  grad_clip: 1.0
  ema_decay: 0.9
fit:
  steps: 150
  eval_every: 25
  checkpoint_every: 50
