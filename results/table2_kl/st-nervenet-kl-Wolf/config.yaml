env:
  env_kwargs: {}
  envs_per_walker: 2
  walkers:
  - Wolf
  xml_files: []
model:
  aggregation: mean
  body_nodes: false
  hidden: 64
  init_log_std: 0.0
  input_layers: []
  kind: nervenet
  log_std: shared
  message: mlp
  message_layers: []
  mlp_layers:
  - 64
  - 64
  output: shared
  output_layers:
  - 64
  propagation_steps: 4
  update: gru
  value: mlp
  value_layers:
  - 64
  - 64
  value_readout: root
ppo:
  adam_eps: 1.0e-05
  clip_coef: 0.2
  clip_value_loss: false
  ent_coef: 0.0
  epochs: 10
  gae_lambda: 0.95
  gamma: 0.99
  kl_early_stop: false
  lr: 0.0003
  lr_max: 0.01
  lr_min: 1.0e-05
  lr_schedule: kl_adaptive
  max_grad_norm: 5.0
  minibatch_size: 64
  norm_adv: true
  norm_obs: true
  norm_reward: true
  obs_clip: 10.0
  reward_clip: 10.0
  steps_per_env: 1024
  target_kl: 0.01
  task_weighting: task
  vf_coef: 0.5
train:
  checkpoint_every: 5
  env_threads: 1
  keep_checkpoints: 1
  precision: float32
  progress: false
  rollout_threads: 1
  seed: 0
  torch_threads: 1
  total_steps: 1000000
wandb:
  entity: null
  mode: null
  name: null
  project: mtnerve
