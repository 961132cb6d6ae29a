"""What every algorithm shares and none is named in: the agent and the off-policy loop, buffers,
the env checks, GAE, the optimiser, networks, distributions, configs, search spaces, files,
threads and the machine check. Nothing here imports an algorithm or the registry."""
