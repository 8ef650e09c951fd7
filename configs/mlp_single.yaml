# Single-task MLP (64-64) PPO on one walker (Hopper; another with env.walkers=[Wolf]).
#   mtnerve train --config configs/mlp_single.yaml env.walkers=[Wolf]
# NerveNet's settings: 2050 timesteps per batch (2 envs x 1024), 10 epochs, minibatch 64.
model:
  kind: mlp
  mlp_layers: [64, 64]
env:
  walkers: [Hopper]
  envs_per_walker: 2
ppo:
  steps_per_env: 1024
  epochs: 10
  minibatch_size: 64
  lr: 3.0e-4
  lr_schedule: linear
  max_grad_norm: 5.0
train:
  total_steps: 1000000
  seed: 0
  torch_threads: 1
  checkpoint_every: 5
