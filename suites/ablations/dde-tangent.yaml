description: >-
  The direction OMP-DDE's finite difference moves z along, which the paper's z_{t+eps} leaves open: v_hat, the
  JVP's tangent (the default, so DDE approximates OMP-JVP), against v, the true conditional path (TiM's choice).
  With MP1's guidance w = 2 the two targets differ.
methods: [omp-dde]
variants:
  v-hat: {objective: {dde_tangent: v_hat}}
  v: {objective: {dde_tangent: v}}
