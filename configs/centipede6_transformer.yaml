# Size transfer (issue 32, docs/TRANSFER.md): the transformer trained on Centipede-6 with the transfer
# configs' setting (configs/centipede6_nervenet.yaml: 2M steps), the source of its zero-shot cells.
#   mtnerve train --config configs/centipede6_transformer.yaml model.role_embedding=true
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
  walkers: [Centipede-6]
  envs_per_walker: 2
ppo:
  steps_per_env: 1024
  epochs: 10
  minibatch_size: 64
  lr: 3.0e-4
  lr_schedule: linear
  max_grad_norm: 5.0
train:
  total_steps: 2000000
  seed: 0
  torch_threads: 1
  checkpoint_every: 5
