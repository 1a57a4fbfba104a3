# vampo train-agm --preset vpp vpm=VPP_DIR latents=CACHE: VPP-scale Video Former + AGM (GPUs; paper: ~10 epochs).
policy: vpp
clip_path: null  # the VPM folder's text_encoder/ (a converted VPP checkpoint); else clip_path=DIR (clip-vit-base-patch32)
goal_encoder: null  # without init: a converted VPP policy folder, whose goal_encoder/ embeds the goals
heldout: 256
save_vpm: false
feature_cache: false  # features on the fly, as VPP trains: a cache of CALVIN's windows would take ≈ 5 TB (42 MB each)
loop:
  steps: 40000
  batch_size: 64
  lr: 1.0e-4
  weight_decay: 0.05
  warmup_steps: 1000
  log_every: 50
  checkpoint_every: 2000
  device: cuda
  mixed_precision: bf16
