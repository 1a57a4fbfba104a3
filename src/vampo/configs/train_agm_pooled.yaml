# vampo train-agm --preset pooled vpm=VPM_DIR latents=CACHE heldout_latents=CACHE: the tiny AGM on 4 × 4-pooled
# first-step features (policy preset tiny_pooled, 32 tokens per frame) with the ≈ 10⁶ training samples at lr 1e-3
# that benchmarks/agm_budget.py found the head needs. Made for a 1000-episode split's cache (`vampo data generate
# --episodes 1000`, `vampo encode --preset full ... every=8`: 16 077 windows); features 35 min + 26 min here.
policy: tiny_pooled
heldout: 32
loop:
  steps: 4000
  batch_size: 256
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_steps: 100
  threads: 2
  log_every: 50
  checkpoint_every: 500
