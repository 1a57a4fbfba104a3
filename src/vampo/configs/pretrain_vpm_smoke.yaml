# vampo pretrain-vpm --preset smoke latents=CACHE: a few SFT steps of the tiny VPM (CI).
init: tiny
text_dropout: 0.05
heldout: 4
eval_steps: 5
loop:
  steps: 10
  batch_size: 4
  lr: 2.0e-4
  log_every: 5
  threads: 1
  checkpoint_every: 5
