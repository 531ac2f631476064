description: >-
  Learns an easy task on a 2-core CPU in about 30 minutes: a small UNet (64, 128, 256; one block per stage),
  256-point clouds (a prefix of the stored FPS order, itself an FPS subsample), batch 64, the paper's horizons,
  demos and evaluation episodes, no gradient clipping, 150 epochs on Meta-World and 450 on Adroit (the paper's
  3x ratio: an Adroit epoch is about half as many steps). The same 20 seeded episodes at every evaluation, so a
  learning curve compares epochs on the same initial states. An epoch drops its partial last batch (floor(N / 64)
  steps; the references keep it), as omp-bench did before train.drop_last existed, so the quick numbers in the
  README and docs/results.md stay reproducible and earlier quick run folders resume.
horizon: {horizon: 4, n_obs_steps: 2, n_action_steps: 3}
network: {down_dims: [64, 128, 256], blocks_per_stage: 1, mid_blocks: 1, step_embed_dim: 64,
          pointnet_dims: [32, 64, 128]}
data: {demos: 10, points_stored: null}
env: {points: 256, episode_length: null}
train: {epochs: 150, epochs_adroit: 450, batch_size: 64, lr: 3.0e-4, warmup_steps: 200, eval_every: 25,
        train_points: 256, grad_clip: null, drop_last: true}
eval: {episodes: 20, fresh_seeds: false}
