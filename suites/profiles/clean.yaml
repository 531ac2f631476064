description: >-
  The paper's protocol with one change: the same 20 seeded episodes at every evaluation (eval.fresh_seeds false),
  so a run's top-5 is not a maximum over independent 20-episode samples (that maximum is optimistic by about
  +0.25 sigma on Meta-World and up to +1 sigma on Adroit).
extends: paper
eval: {fresh_seeds: false}
