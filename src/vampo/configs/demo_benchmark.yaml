# vampo demo --preset benchmark --out DIR: the demo on the whole built-in benchmark (33 tasks), ABC→D. From the
# shipped tiny policy: its VPM's 48 training episodes (seed 0) + 8 held-out ones, GRPO on the VPM, the AGM retrained on
# the post-trained features (fine-tuned from the base AGM), three variants evaluated on the same 50 chains of scene D
# (~18 min on 2 CPU cores). The base is at the floor here (docs/results.md): `--preset full` runs the demo suite.
env: tabletop
base: shipped
threads: 2
train_data: {episodes: 48, chain_len: 5, seed: 0}
val_data: {episodes: 8, chain_len: 5, seed: 1}
# The base VPM's clip: 8 frames 4 env steps apart; a window at every 16th frame, to each subtask's end (pad_end, as
# the shipped head's training windows: the AGM retrain must see how subtasks end).
encode: {num_frames: 8, frame_stride: 4, action_chunk: 10, every: 16, pad_end: true, shard_size: 256, batch_size: 32}
val_every: 8
heldout: 32
latent_steps: 10  # the GRPO schedule (first σ 700 = the feature-extraction σ)
videos: 3
post_train: {preset: full, loop: {steps: 30, checkpoint_every: 10}}
train_agm: {preset: retrain}
evaluate: {preset: full, env: {num_chains: 50, batch: 50}, record: 2}
er: {preset: full, states: 12, projection_dim: 32, threads: 2}
