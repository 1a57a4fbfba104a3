# vampo post-train --preset svd --vpm PATH --latents PATH: paper settings at SVD/VPP scale (GPUs, e.g.
# torchrun --nproc_per_node 8 -m vampo post-train --preset svd --vpm ckpt/vpp_vpm --latents cache/abc --out runs/grpo).
policy: tiny_vpm  # replace with --vpm PATH (a converted VPP policy's vpm/, or a VPM folder)
eval_size: 64
grpo:
  group_size: 8          # paper Table S2
  num_steps: 20          # reference: 20 sampling steps, only step 0 stochastic
  stochastic_steps: 1
  sigma_min: 0.002
  sigma_max: 700.0
  clip_range: 0.2        # paper Table S2
  adv_clip: 2.0          # reference code
  l1_weight: 1.0
  cos_weight: 1.0
  reward: latent_per_frame   # the reference code's per-frame reward and advantage
  tail_chunk: 16         # clips per UNet call in the ODE tail and the held-out evaluation (B·G = 64 at once: 1024 frames)
loop:
  steps: 1400            # paper: best at 1400 (400 already helps)
  batch_size: 8          # paper Table S2 (per rank)
  lr: 1.0e-6             # paper Table S2 (post-training)
  grad_clip: 1.0
  mixed_precision: bf16
  gradient_checkpointing: true
  device: auto
  eval_every: 100
  checkpoint_every: 100
