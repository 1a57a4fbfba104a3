# vampo encode --preset svd data=CALVIN/training vae=VPP_CHECKPOINT: 16-frame windows, SVD VAE, 256² frames (GPU).
num_frames: 16
frame_stride: 1
action_chunk: 10
gripper: true
shard_size: 256
batch_size: 64
device: cuda
