# vampo train-agm --preset full vpm=VPM_DIR latents=CACHE: the tiny AGM shipped in vampo/assets (2 CPU cores).
policy: tiny
heldout: 32
loop:
  steps: 3000  # the shipped AGM (proprioception token; still improving at 1500)
  batch_size: 16
  lr: 3.0e-4
  weight_decay: 0.01
  warmup_steps: 20
  threads: 1  # 1 torch thread is fastest on a busy 2-core machine
  log_every: 25
  checkpoint_every: 500
