description: >-
  The weight of directional alignment, which the paper does not give (omp-bench's default is 1.0, a documented
  choice): lambda_da in 0.1, 0.5, 1, 2 for OMP-JVP and OMP-DDE. Run it on the medium and hard groups before the
  full table; lambda_da 0 is the loss ablation's no-da variant (OMP-JVP then equals MP1).
methods: [omp-jvp, omp-dde]
variants:
  lambda-0.1: {objective: {lambda_da: 0.1}}
  lambda-0.5: {objective: {lambda_da: 0.5}}
  lambda-1: {objective: {lambda_da: 1.0}}
  lambda-2: {objective: {lambda_da: 2.0}}
