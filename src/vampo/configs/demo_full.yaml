# vampo demo --preset full --out DIR: the README's main job, on the demo suite (the drawer / slider / LED / bulb tasks,
# scenes A–D, trained and evaluated on the same scenes as CALVIN's D→D). From the shipped suite policy (the tiny VPM +
# the suite head): 48 new expert chains of the suite (seed 11) + 8 held-out ones, GRPO on the VPM, the AGM retrained
# on the post-trained features (from the base heads, with the head's goal recipe), and the three rows evaluated on
# the same 200 chains with the same policy noise (docs/results.md, "The demo suite", for its time on 2 CPU cores).
# `--preset benchmark` is the same on the whole benchmark's ABC→D.
# Stage blocks start from the stage presets (`preset:`) and change only what the demo needs.
env: tabletop
base: shipped:suite
threads: 2
train_data: {episodes: 48, chain_len: 5, seed: 11, suite: fixtures, scenes: [A, B, C, D], expert_speed: [0.65, 1.0]}
val_data: {episodes: 8, chain_len: 5, seed: 12, suite: fixtures, scenes: [A, B, C, D], expert_speed: [0.65, 1.0]}
# The base VPM's clip: 8 frames 4 env steps apart; a window at every 16th frame, to each subtask's end (pad_end: the
# head was trained on windows that reach how a subtask ends; a retrain on windows that stop 28 frames before it
# unlearns it, docs/results.md).
encode: {num_frames: 8, frame_stride: 4, action_chunk: 10, every: 16, pad_end: true, shard_size: 256, batch_size: 32}
val_every: 8
heldout: 32
latent_steps: 10  # the GRPO schedule (first σ 700 = the feature-extraction σ)
videos: 3
post_train: {preset: full, loop: {steps: 30, checkpoint_every: 10}}
# the suite head's goal recipe: goal noise 0.025, goals mixed with their exclusive twin's (docs/design.md §4)
train_agm: {preset: retrain, goal_noise: 0.025, goal_twin_mix: 1.0}
# Two batches of 100 chains side by side in forked workers (workers 0: one per torch thread on CPU, 1 on a GPU).
evaluate: {preset: full, env: {suite: fixtures, scenes: [A, B, C, D], num_chains: 200, batch: 100, workers: 0},
           record: 2}
er: {preset: full, states: 12, projection_dim: 32, threads: 2}
# control=true adds the row post_agm (the same retrain on the base VPM's features; ~11 min more on 2 cores): the
# retrain moves the head by itself, and post_vpm_post_agm − post_agm is what post-training adds beyond it.
control: false
