# Single-task NerveNet on gymnasium's Ant, a body mtnerve does not bundle (docs/custom-bodies.md).
#   mtnerve train --config configs/examples/ant_nervenet.yaml --run-dir runs/ant
#   mtnerve eval --checkpoint runs/ant --xml "$(python -c 'from mtnerve.config import resolve_asset; print(resolve_asset("gymnasium:ant.xml"))')"
# The Ant's own task constants, as gymnasium's Ant-v5 sets them (frame skip 5 on its 0.01 s timestep,
# control cost 0.5, reset noise 0.1, healthy torso height 0.2-1.0 m), plus an upright rule: an episode
# also ends once the torso tips past its side, so a flipped Ant stops earning the alive bonus.
# PPO: the single-task settings of configs/nervenet_single.yaml.
model:
  kind: nervenet
  hidden: 64
  propagation_steps: 4
  value: mlp
env:
  walkers: []
  xml_files: ["gymnasium:ant.xml"]
  envs_per_walker: 2
  body_kwargs:
    ant:
      frame_skip: 5
      ctrl_cost: 0.5
      reset_noise: 0.1
      reset_noise_kind: cheetah
      termination: {torso_z_range: [0.2, 1.0], min_root_up: 0.0}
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
