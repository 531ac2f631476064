"""One run: the training loop (train), periodic seeded evaluation (evaluate), re-evaluation of a finished run
(reeval) and the worker process that a sweep launches for each run (worker)."""
