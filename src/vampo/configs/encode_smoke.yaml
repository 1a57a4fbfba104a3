# vampo encode --preset smoke data=SPLIT vae=VAE_OR_VPM_DIR: 64 windows, tiny VAE (seconds on 2 cores).
num_frames: 8
frame_stride: 4
action_chunk: 10
every: 8
gripper: true
shard_size: 32
batch_size: 16
limit: 64
