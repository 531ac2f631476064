"""The baselines' objectives on omp-bench's shared Policy: MP1, FlowPolicy, DP3 (and Simple DP3)."""
