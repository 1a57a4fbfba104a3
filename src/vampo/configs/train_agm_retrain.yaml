# vampo train-agm --preset retrain vpm=POST_TRAINED_VPM init=BASE_POLICY latents=CACHE: the paper's AGM retrain
# (stage 4): the base policy's Video Former + AGM fine-tuned on a post-trained VPM's first-step features (the
# architecture is init's own). The demo's recipe: 200 steps of 64 windows at lr 2e-5 with a cosine decay (about a
# minute on 2 CPU cores). 300 steps of 16 at a constant 1e-4 lost half the suite head's Avg Len on its own base
# features (1.035 → 0.51, 200 chains); this recipe on the same windows: 1.265 (docs/results.md).
heldout: 32
loop:
  steps: 200
  batch_size: 64
  lr: 2.0e-5
  lr_schedule: cosine
  warmup_steps: 20
  log_every: 25
  checkpoint_every: 100
  threads: 2
