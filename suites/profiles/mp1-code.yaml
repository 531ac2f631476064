description: >-
  The protocol of MP1's released code (LogSSim/MP1 train.py) rather than the paper's text: 1005 epochs on every
  task, Adroit included, under a cosine schedule built for the yaml's 3000 epochs (the rate ends near 0.76e-4,
  never annealed), 20 generated demos of which 2% (one episode) are held out for validation, so 19 are trained
  on. Everything else as `paper`. Compare MP1 and OMP-JVP under this and under `paper`.
extends: paper
data: {demos: 20, holdout_validation: true}
train: {epochs: 1005, epochs_adroit: 1005, lr_schedule_epochs: 3000}
