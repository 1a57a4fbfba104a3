# vampo demo --preset full --out DIR: the README's main job (≤ 30 min on 2 CPU cores). From the shipped tiny
# policy: its VPM's 48 training episodes (seed 0) + 8 held-out ones, GRPO on the VPM, the AGM retrained on the
# post-trained features (fine-tuned from the base AGM), three variants evaluated on the same 50 chains of scene D.
base: shipped
cpu_threads: 2
train_data: {episodes: 48, chain_len: 5, seed: 0}
val_data: {split: validation, episodes: 8, chain_len: 5, seed: 1}
# The base VPM's clip: 8 frames 4 env steps apart; every 8th window (neighbours overlap in 7 of 8 frames).
encode: {num_frames: 8, frame_stride: 4, action_chunk: 10, every: 8, shard_size: 256, batch_size: 32}
val_every: 8
heldout: 32
latent_steps: 10  # the GRPO schedule (first σ 700 = the feature-extraction σ)
videos: 3
post_train:
  cpu_threads: 2
  eval_size: 32
  grpo:
    group_size: 8
    batch_size: 2  # conditions per iteration (× G = 16 rollouts); the paper's 8 is for GPUs
    num_steps: 10
    sigma_max: 700.0
    lr: 1.0e-4
    grad_clip: 1.0
    adam_eps: 1.0e-15  # per-parameter gradients ~1e-9 (first-step log-prob ∝ 1/σ_up): below Adam's default eps
  fit: {steps: 30, eval_every: 10, checkpoint_every: 10}
train_agm:
  heldout: 32
  loop: {steps: 300, batch_size: 16, lr: 1.0e-4, warmup_steps: 20, log_every: 25, checkpoint_every: 100, threads: 2}
evaluate: {num_chains: 50, chain_len: 5, batch: 50, max_steps: 360, record: 2}
er: {states: 12, chain_len: 5, projection_dim: 32, cpu_threads: 2}
