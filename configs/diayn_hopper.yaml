# DIAYN: 20 skills without a reward on one walker (Hopper; another with env.walkers=[HalfHumanoid]),
# SAC underneath with the standard 256-256 MLPs and the paper's fixed temperature 0.1. The discriminator
# sees the whole observation, as the original's did (diayn.prior: xvel_height narrows it to the
# torso's forward velocity and height).
#   mtnerve train --config configs/diayn_hopper.yaml
#   mtnerve eval --checkpoint runs/<run> --env mtnerve/Walker-Hopper-v0 --skill 3
# The paper: 50 skills, 300-300 networks, about 10M steps; here 20 skills and 1M steps, about 5 h on one
# core of a 2-vCPU AMD EPYC.
algo: diayn
model:
  kind: mlp
env:
  walkers: [Hopper]
  envs_per_walker: 1
sac:
  batch_size: 256
  buffer_size: 1000000
  learning_starts: 10000
  updates_per_step: 1.0
  hidden: [256, 256]
  steps_per_iteration: 1000
diayn:
  skills: 20
  alpha: 0.1
  prior: obs
  hidden: [256, 256]
train:
  total_steps: 1000000
  seed: 0
  torch_threads: 1
  checkpoint_every: 10
