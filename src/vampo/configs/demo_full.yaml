# vampo demo --preset full --out DIR: the README's main job, on the demo suite (the drawer / slider / LED / bulb tasks,
# scenes A–D, trained and evaluated on the same scenes as CALVIN's D→D). From the shipped suite policy (the tiny VPM +
# the suite head): 48 new expert chains of the suite (seed 11) + 8 held-out ones, GRPO on the VPM, the AGM retrained
# on the post-trained features (from the base heads, with the head's goal noise), and the three rows evaluated on
# the same 200 chains with the same policy noise: 38 min 38 s on 2 CPU cores (docs/results.md, "The demo suite").
# `--preset benchmark` is the same on the whole benchmark's ABC→D.
# Stage blocks start from the stage presets (`preset:`) and change only what the demo needs.
env: tabletop
base: shipped:suite
threads: 2
train_data: {episodes: 48, chain_len: 5, seed: 11, suite: fixtures, scenes: [A, B, C, D], expert_speed: [0.65, 1.0]}
val_data: {episodes: 8, chain_len: 5, seed: 12, suite: fixtures, scenes: [A, B, C, D], expert_speed: [0.65, 1.0]}
# The base VPM's clip: 8 frames 4 env steps apart; every 8th window (neighbours overlap in 7 of 8 frames).
encode: {num_frames: 8, frame_stride: 4, action_chunk: 10, every: 8, shard_size: 256, batch_size: 32}
val_every: 8
heldout: 32
latent_steps: 10  # the GRPO schedule (first σ 700 = the feature-extraction σ)
videos: 3
post_train: {preset: full, loop: {steps: 30, checkpoint_every: 10}}
train_agm: {preset: retrain, goal_noise: 0.025}  # the suite head was trained with goal noise 0.025
evaluate: {preset: full, env: {suite: fixtures, scenes: [A, B, C, D], num_chains: 200, batch: 200}, record: 2}
er: {preset: full, states: 12, projection_dim: 32, threads: 2}
