# Single-task transformer on one walker (Hopper; another with env.walkers=[Wolf]): the setting of
# configs/nervenet_single.yaml with the transformer of configs/transformer_multitask.yaml.
#   mtnerve train --config configs/transformer_single.yaml env.walkers=[Wolf]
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
