# vampo ablate --preset smoke --out DIR: two post-training variants on the demo's smoke data (seconds; CI).
demo: smoke
variants:
  grpo_1step_latent: []
  ddpo: [grpo.algo=ddpo]
