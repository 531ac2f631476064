description: >-
  The paper's protocol: DP3-sized UNet (512, 1024, 2048; about 255 M parameters), horizon 4 / obs 2 / execute 3,
  batch 128, AdamW 1e-4 with 500 warm-up steps, 1000 epochs on Meta-World and 3000 on Adroit, 10 demos,
  20 evaluation episodes every 200 epochs. GPU work (about 19 s per training step on a 2-core CPU).
horizon: {horizon: 4, n_obs_steps: 2, n_action_steps: 3}
data: {demos: 10, points_stored: 1024}
env: {points: 512, episode_length: 200}
train: {epochs: 1000, epochs_adroit: 3000, batch_size: 128, lr: 1.0e-4, warmup_steps: 500, eval_every: 200}
eval: {episodes: 20}
