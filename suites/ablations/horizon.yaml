description: >-
  Prediction / execution horizon (the paper's horizon sensitivity table), two observation steps each:
  short 4 / 3 (the default), medium 8 / 4, long 16 / 8.
variants:
  short: {horizon: {horizon: 4, n_action_steps: 3, n_obs_steps: 2}}
  medium: {horizon: {horizon: 8, n_action_steps: 4, n_obs_steps: 2}}
  long: {horizon: {horizon: 16, n_action_steps: 8, n_obs_steps: 2}}
