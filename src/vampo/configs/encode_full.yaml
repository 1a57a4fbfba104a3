# vampo encode --preset full data=SPLIT vae=VAE_OR_VPM_DIR: every 4th annotated window of the split, tiny VAE.
# Clips of 8 frames 4 steps apart (28 env steps ≈ half a subtask); the action chunk is the next 10 steps.
num_frames: 8
frame_stride: 4
action_chunk: 10
every: 4
gripper: true
shard_size: 256
batch_size: 32
