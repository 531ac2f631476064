description: >-
  Learns an easy task on a 2-core CPU in about 30 minutes: a small UNet (64, 128, 256; one block per stage),
  256-point clouds (a prefix of the stored FPS order, itself an FPS subsample), batch 64, the paper's horizons,
  demos and evaluation episodes.
horizon: {horizon: 4, n_obs_steps: 2, n_action_steps: 3}
network: {down_dims: [64, 128, 256], blocks_per_stage: 1, mid_blocks: 1, step_embed_dim: 64,
          pointnet_dims: [32, 64, 128]}
data: {demos: 10, points_stored: 1024}
env: {points: 256, episode_length: 200}
train: {epochs: 150, epochs_adroit: 150, batch_size: 64, lr: 3.0e-4, warmup_steps: 200, eval_every: 25,
        train_points: 256}
eval: {episodes: 20}
