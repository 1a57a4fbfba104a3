name: tabletop
scenes:
- A
- B
- C
- D
split: validation
episodes: 40
chain_len: 5
suite: fixtures
seed: 5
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
