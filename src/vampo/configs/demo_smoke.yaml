# vampo demo --preset smoke --out DIR: every stage of the demo at toy size on the shipped policy (CI; ~1 min on
# 2 cores). The numbers mean nothing at this size; the run checks that the pipeline holds together.
env: tabletop
base: shipped
threads: 1
train_data: {episodes: 2, chain_len: 2, batch: 2, seed: 0}
val_data: {episodes: 1, chain_len: 2, batch: 1, seed: 1}
encode: {num_frames: 8, frame_stride: 4, action_chunk: 10, every: 16, limit: 16, shard_size: 16, batch_size: 16}
val_every: 16
val_limit: 4
heldout: 4
latent_steps: 4
videos: 1
post_train:
  preset: full
  eval_size: 4
  grpo: {group_size: 4, num_steps: 4}
  loop: {steps: 2, batch_size: 1, eval_every: 1, checkpoint_every: 2, progress: false, threads: 1, tensorboard: false}
train_agm:
  heldout: 2
  max_windows: 8
  loop: {steps: 2, batch_size: 4, lr: 1.0e-4, log_every: 1, checkpoint_every: 2, threads: 1, tensorboard: false}
evaluate: {preset: smoke, env: {num_chains: 2, chain_len: 2, batch: 2, max_steps: 20}, record: 1}
control: true  # the retrain control row post_agm (off in the full preset: ~9 more minutes there)
long_chains: 3  # the rows on chains of 3 too (the full preset's L-CALVIN evaluation, at toy size)
er: {preset: smoke, states: 2, projection_dim: 8, threads: 1}
