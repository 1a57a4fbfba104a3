name: tabletop
scenes:
- A
- B
- C
- D
split: training
episodes: 400
chain_len: 5
suite: fixtures
seed: 3
image_size: 64
gripper_size: 32
max_steps: 360
batch: 16
noise: 0.1
expert_speed:
- 0.65
- 1.0
paraphrases: train
compress: true
