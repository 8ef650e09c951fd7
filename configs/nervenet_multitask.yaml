# Multi-task NerveNet over the five walkers (the paper's Table 2 setting).
#   mtnerve train --config configs/nervenet_multitask.yaml
# NerveNet computed a gradient per task on a minibatch of 64 and averaged them; one mixed
# minibatch of 64 samples per body (5 x 64 = 320) with the per-task average (task_weighting: task)
# is the same estimator in one backward pass. 8 envs x 256 steps = 2048 samples per body per
# iteration, close to the paper's 2050 timesteps per batch (and the single-task configs' 2 x 1024);
# 8 envs rather than 2 share each control step's one batched policy forward four times wider.
model:
  kind: nervenet
  hidden: 64
  propagation_steps: 4
  aggregation: mean
  update: gru
  value: mlp
env:
  walkers: [HalfHumanoid, Hopper, Horse, Ostrich, Wolf]
  envs_per_walker: 8
ppo:
  steps_per_env: 256
  epochs: 10
  minibatch_size: 320
  gamma: 0.99
  gae_lambda: 0.95
  clip_coef: 0.2
  lr: 3.0e-4
  lr_schedule: linear
  max_grad_norm: 5.0
  task_weighting: task
train:
  total_steps: 5000000
  seed: 0
  torch_threads: 1
  precision: float32  # bfloat16: the update's propagation (message and GRU projections) in bf16, all else float32 (faster on AMX CPUs; mtnerve/precision.py)
  checkpoint_every: 5
  keep_checkpoints: 3
