"""Core: typed run settings and their resolution (config), user-facing errors, the software stack of a run
(stack), atomic writes and small file formats (store). Imports nothing else from omp_bench."""
