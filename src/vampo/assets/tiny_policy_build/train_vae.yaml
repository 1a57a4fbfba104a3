preset: tiny
data: /tmp/real/data/training
cameras:
- rgb_static
- rgb_gripper
kl_weight: 1.0e-06
scale_samples: 256
loop:
  steps: 300
  batch_size: 16
  lr: 0.001
  weight_decay: 0.0
  warmup_steps: 20
  grad_clip: 1.0
  log_every: 25
  checkpoint_every: 100
  seed: 0
  device: auto
  tensorboard: true
  mixed_precision: 'no'
  threads: 1
