# A small multi-task run over all five walkers that finishes in a few minutes on 2 CPU cores:
#   mtnerve train --config configs/default.yaml
# The same NerveNet as configs/nervenet_multitask.yaml with a shorter run (30k env steps per walker),
# shorter rollouts and fewer, larger minibatches (fast on a CPU). What to expect at this budget:
# HalfHumanoid, Hopper and Ostrich learn to stay up and start to move (return, episode length and
# metres per episode rise). Horse and Wolf stand on their own under random actions and earn the alive
# bonus for up to 1000 steps; their first learned gait lunges about 1 m forward and falls within about
# 100 steps, so their return and episode length FALL while their metres per episode rise. The progress
# bar shows metres per episode (distance/<walker> in metrics.jsonl), and the run ends with a table of
# each walker's return, metres and episode length. Walking gaits need longer runs (docs/training.md).
model:
  kind: nervenet
  hidden: 64
  propagation_steps: 4
  value: mlp
env:
  walkers: [HalfHumanoid, Hopper, Horse, Ostrich, Wolf]
  envs_per_walker: 2
ppo:
  steps_per_env: 256
  epochs: 5
  minibatch_size: 640
  lr: 1.0e-3
  lr_schedule: linear
  max_grad_norm: 5.0
train:
  total_steps: 150000
  seed: 0
  torch_threads: 1
  env_threads: 2  # each body's envs step as one MuJoCo batch on both cores; the rollout is the same on any count
  precision: float32  # bfloat16: the update's propagation (message and GRU projections) in bf16, all else float32 (faster on AMX CPUs; mtnerve/precision.py)
  checkpoint_every: 5
