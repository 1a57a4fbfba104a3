# vampo train-agm --preset suite vpm=VPM_DIR latents=CACHE heldout_latents=CACHE: the `pooled` recipe (policy
# tiny_pooled, 4000 × 256 samples at lr 1e-3) with the training density ln σ ~ N(0, 2²) instead of EDM's
# N(−1.2, 1.2²), which almost never trains where the sampler starts (σ = 80). On the demo suite's 400 chains
# (26 k windows, every 4th frame) it took the head from 0.15 to 0.39 of first subtasks, Avg Len 0.20 → 0.72 on
# 100 chains (docs/results.md, "The demo suite"). Features in fp32: `feature_dtype=bf16` is 1.7× faster on a CPU
# with bf16 units and 8× slower on one without (docs/design.md); a head trained on bf16 features is evaluated with
# `feature_dtype=bf16`.
preset: pooled
sigma_p_mean: 0.0
sigma_p_std: 2.0
loop:
  eval_every: 1000
