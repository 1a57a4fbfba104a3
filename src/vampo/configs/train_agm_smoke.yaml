# vampo train-agm --preset smoke vpm=VPM_DIR latents=CACHE: a few steps of the tiny Video Former + AGM (CI).
policy: tiny
heldout: 4
loop:
  steps: 10
  batch_size: 8
  lr: 3.0e-4
  log_every: 5
  threads: 1
  checkpoint_every: 5
