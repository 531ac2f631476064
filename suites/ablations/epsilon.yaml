description: >-
  OMP-DDE's finite-difference step epsilon (the paper's sensitivity table); 0.005 is the default.
methods: [omp-dde]
variants:
  eps-0.005: {objective: {epsilon: 0.005}}
  eps-0.01: {objective: {epsilon: 0.01}}
  eps-0.001: {objective: {epsilon: 0.001}}
  eps-0.0005: {objective: {epsilon: 0.0005}}
  eps-0.0001: {objective: {epsilon: 0.0001}}
