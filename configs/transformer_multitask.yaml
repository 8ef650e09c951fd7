# Multi-task transformer over the five walkers (issue 32): the Table 2 setting of
# configs/nervenet_multitask.yaml with NerveNet's message passing replaced by attention over the
# body's nodes (mtnerve/models/transformer.py: one token per node through NerveNet's input networks,
# 3 pre-norm layers, d 64, 2 heads, feed-forward 128, a learned per-head bias by hop distance and
# parent/child direction). Same PPO settings, same value MLP.
#   mtnerve train --config configs/transformer_multitask.yaml
model:
  kind: transformer
  hidden: 64
  attention_layers: 3
  attention_heads: 2
  attention_ff: 128
  attention_bias: hops
  max_hops: 4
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
