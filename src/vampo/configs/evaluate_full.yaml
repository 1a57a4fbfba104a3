# vampo evaluate --preset full --out DIR policy=...: CALVIN's protocol on the tabletop at CPU scale, 200 chains of 5
# on the unseen scene D.
env:
  name: tabletop
  num_chains: 200
  chain_len: 5
  batch: 100
  # the batches side by side in forked workers, one per torch thread on CPU: 1.3–1.4× faster on 2 cores; each chain
  # keeps its own noise (the 1-thread floats differ from 2 threads in the last bits, which flip some chains)
  workers: 0
record: 4
