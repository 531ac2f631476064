"""Many runs: suites and grids (suites), the plan of a sweep and its execution (sweeper), where runs execute
(executors: local pool, Slurm via submitit, Ray) and how their state is watched (progress)."""
