# vampo evaluate --env calvin --preset experts --out DIR policy=expert: the scripted experts' per-task success in
# real CALVIN (scene D), judged by CALVIN's own task checker; 20 one-task episodes per task from CALVIN's start
# states (docs/calvin.md). env.tasks=[articulated] for the eight articulated tasks only.
env:
  name: calvin
  scene: D
  tasks: [experts]
  episodes_per_task: 20
  max_steps: 360
  batch: 1
record: 0
