# A handful of chains: checks the loop end to end in seconds.
num_chains: 8
chain_len: 5
batch: 8
record: 1
