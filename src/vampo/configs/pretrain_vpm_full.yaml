# vampo pretrain-vpm --preset full latents=CACHE vae=VAE_DIR: the tiny VPM shipped in vampo/assets (2 CPU cores);
# the shipped one then annealed 300 steps at lr 1e-4 (--resume loop.steps=1900 loop.lr=1.0e-4, src/vampo/assets/README.md).
init: tiny
text_dropout: 0.05
heldout: 32
eval_every: 400
loop:
  steps: 1600
  batch_size: 8
  lr: 5.0e-4
  warmup_steps: 50
  threads: 1  # 1 torch thread is fastest on a busy 2-core machine
  log_every: 25
  checkpoint_every: 200
