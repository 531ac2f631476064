description: >-
  The paper's loss ablation (Table 2): OMP with both auxiliary losses, without directional alignment (-L_DA;
  OMP-JVP then equals MP1), without the dispersive loss (-L_dis), and without both.
methods: [omp-jvp, omp-dde]
variants:
  full: {}
  no-da: {objective: {lambda_da: 0}}
  no-disp: {objective: {lambda_disp: 0}}
  no-da-no-disp: {objective: {lambda_da: 0, lambda_disp: 0}}
