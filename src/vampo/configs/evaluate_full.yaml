# CALVIN protocol at CPU scale: 200 chains of 5 on the unseen scene D.
num_chains: 200
chain_len: 5
batch: 100
record: 4
