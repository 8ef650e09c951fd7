# SAC with the standard 256-256 MLP actor and twin critics on one walker (Hopper; another with
# env.walkers=[Wolf]): SB3's and CleanRL's settings, SB3 zoo's 10k random steps on MuJoCo bodies.
#   mtnerve train --config configs/sac_single.yaml env.walkers=[Wolf]
# One gradient step per env step: about 65 env steps/s on one core of a 2-vCPU AMD EPYC, so 300k steps
# take about 1.3 h and 1M about 4.3 h (tools/bench_sac.py). The replay buffer is saved beside each
# checkpoint (replay/, about 108 MB for Hopper at 1M transitions).
algo: sac
model:
  kind: mlp
env:
  walkers: [Hopper]
  envs_per_walker: 1
sac:
  gamma: 0.99
  tau: 0.005
  lr: 3.0e-4
  batch_size: 256
  buffer_size: 1000000
  learning_starts: 10000
  updates_per_step: 1.0
  hidden: [256, 256]
  learn_alpha: true
  steps_per_iteration: 1000
train:
  total_steps: 1000000
  seed: 0
  torch_threads: 1
  checkpoint_every: 10
