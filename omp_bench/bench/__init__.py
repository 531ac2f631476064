"""Performance tools: training memory, batch-1 latency and train-step timing (the `profile-*` commands)."""
