description: >-
  Exercises every part of a run in a few minutes on a CPU (2 demos, a tiny UNet, a few steps, 2 short
  evaluation episodes). It does not learn; it proves the pipe is connected.
horizon: {horizon: 4, n_obs_steps: 2, n_action_steps: 3}
network: {down_dims: [32, 64, 128], blocks_per_stage: 1, mid_blocks: 1, step_embed_dim: 32,
          pointnet_dims: [32, 64, 128]}
data: {demos: 2, points_stored: 256}
env: {points: 128, episode_length: 100}
train: {epochs: 2, epochs_adroit: 2, steps_per_epoch: 5, batch_size: 16, warmup_steps: 5, eval_every: 1,
        train_points: 128, log_every: 5}
eval: {episodes: 2}
