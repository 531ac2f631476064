description: >-
  The paper's protocol as the reference code ran it: DP3-sized UNet (512, 1024, 2048; about 255 M parameters),
  horizon 4 / obs 2 / execute 3, batch 128, AdamW 1e-4 with 500 warm-up steps, no gradient clipping, 1000 epochs
  on Meta-World and 3000 on Adroit, 10 demos, an epoch one pass that keeps its partial last batch (ceil(N / 128)
  steps, as the references' DataLoader), 20 evaluation episodes every 200 epochs on fresh seeds per evaluation.
  Per-task reference values: Meta-World demos store 1024 points (evaluated on 512), Adroit 512 throughout; pen
  episodes are 100 simulator steps, every other task's 200. GPU work (about 10 s per training step on a 2-core
  CPU). docs/protocol.md lists every difference from the paper's text and the references' code.
horizon: {horizon: 4, n_obs_steps: 2, n_action_steps: 3}
data: {demos: 10, points_stored: null}
env: {points: 512, episode_length: null}
train: {epochs: 1000, epochs_adroit: 3000, batch_size: 128, lr: 1.0e-4, warmup_steps: 500, eval_every: 200,
        grad_clip: null, lr_schedule_epochs: null, tf32: null, drop_last: false,
        keep_top_k: 5, kept_precision: float16, keep_resume_state: false}
eval: {episodes: 20, fresh_seeds: true}
