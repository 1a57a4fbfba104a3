# vampo pretrain-vpm --preset full latents=CACHE vae=VAE_DIR: the tiny VPM shipped in vampo/assets (2 CPU cores).
init: tiny
text_dropout: 0.05
heldout: 32
eval_every: 0
loop:
  steps: 400
  batch_size: 8
  lr: 5.0e-4
  warmup_steps: 50
  threads: 1  # 1 torch thread is fastest on a busy 2-core machine
  log_every: 25
  checkpoint_every: 100
