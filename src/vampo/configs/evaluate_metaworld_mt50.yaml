# All 50 v3 tasks (MT50), 10 seeded episodes each, MetaWorld's 500-step horizon.
tasks: mt50
episodes_per_task: 10
batch: 10
record: 2
