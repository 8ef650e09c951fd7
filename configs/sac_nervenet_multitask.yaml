# SAC with one NerveNet actor shared by several walkers (Hopper, HalfHumanoid): its output network
# gives every joint its mean and its log std (model.log_std: state); each body has its own 256-256 MLP
# twin critics, replay buffer and temperature, and every gradient step takes a minibatch of 256 from
# each body (mtnerve/sac/sac.py).
#   mtnerve train --config configs/sac_nervenet_multitask.yaml
# Cost: a gradient step passes 2 x 256 samples of every body through the graph network (s and s'),
# against PPO's 10 passes per sample over a 2048-sample batch; at one update per env step that is about
# 9 env steps/s over three walkers on a busy 2-vCPU AMD EPYC (600k steps: 18 h). So this config takes
# one update per 4 env steps of each body (updates_per_step 0.25, SB3's train_freq 4), the one setting
# here away from SAC's standard, chosen for the budget, not tuned.
algo: sac
model:
  kind: nervenet
  hidden: 64
  propagation_steps: 4
  log_std: state
env:
  walkers: [Hopper, HalfHumanoid]
  envs_per_walker: 1
sac:
  batch_size: 256
  buffer_size: 1000000
  learning_starts: 10000
  updates_per_step: 0.25
  hidden: [256, 256]
  steps_per_iteration: 1000
train:
  total_steps: 400000
  seed: 0
  torch_threads: 1
  checkpoint_every: 10
