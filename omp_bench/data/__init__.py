"""Demonstrations (expert rollouts -> zarr) and the replay buffer with its sequence sampler."""
