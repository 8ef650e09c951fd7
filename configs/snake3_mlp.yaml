# Size transfer (issue 20, docs/TRANSFER.md): mlp trained on Snake-3 (2 actuated hinges, 8 observations), the source of the
# zero-shot table and of the fine-tuning runs.
#   mtnerve train --config configs/snake3_mlp.yaml
#   mtnerve train --config configs/snake3_mlp.yaml env.walkers=[Snake-4] train.total_steps=500000   # from scratch
# Budget: 1000000 env steps (the original trained Centipede for several million; this is what two
# CPU cores allow beside the Table-2 campaign). NerveNet's PPO settings: 2050 timesteps per batch
# (2 envs x 1024), 10 epochs, minibatch 64, Adam 3e-4 annealed linearly, gradient clip 5.
model:
  kind: mlp
  mlp_layers: [64, 64]
env:
  walkers: [Snake-3]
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
