# Size transfer (issue 20, docs/TRANSFER.md), part 2 of 2: fine-tuning on Centipede-8 and Snake-4 from
# the part-1 policies. Run it only after part 1 (configs/campaigns/transfer.yaml) has finished and
# `python tools/transfer.py prepare` has written the MLPP/MLPAA starting points under
# results/transfer/init/ (tools/transfer.py reproduce does both in order).
# Each run's init_from names the run dir (or checkpoint) whose weights it starts from; only a new run
# reads it (a resumed run continues from its own checkpoint). Paths are relative to the repository root.
results_dir: results/transfer
runs:
  # Fine-tuning settings pilot on Snake-4 (docs/TRANSFER.md "Fine-tuning settings"): the s4-ft runs below restart
  # the lr at 3e-4 on a policy that its source sharpened at an lr annealed to 0, and their per-body value
  # network starts fresh. Each setting below is applied to all three fine-tuned methods alike:
  #   -kla:   10 value warm-up iterations, then NerveNet's adaptive lr (target KL 0.01) from 3e-4
  #   -lowlr: 10 value warm-up iterations, then the linear schedule from 3e-5 (a tenth)
  #   -std:   10 value warm-up iterations, the log std restarted at its fresh value (train.init_fresh=[log_std],
  #           exploring as a new policy does), the project's lr schedule (added after -kla's first 120k steps)
  # The Centipede-8 runs after them take the setting the pilot's rule (written in docs/TRANSFER.md
  # before its result) picked: -std, the only one whose fine-tuned NerveNet reached the Snake-4
  # from-scratch final return. The Snake-4 runs without a suffix stay as measured.
  - {name: s4-ft-nervenet-kla, config: configs/snake3_nervenet.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'ppo.lr_schedule=kl_adaptive', 'ppo.target_kl=0.01'], init_from: results/transfer/s3-nervenet}
  - {name: s4-ft-mlpaa-kla, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'ppo.lr_schedule=kl_adaptive', 'ppo.target_kl=0.01'], init_from: results/transfer/init/s4-mlpaa}
  - {name: s4-ft-mlpp-kla, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'ppo.lr_schedule=kl_adaptive', 'ppo.target_kl=0.01'], init_from: results/transfer/init/s4-mlpp}
  - {name: s4-ft-nervenet-lowlr, config: configs/snake3_nervenet.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'ppo.lr=3.0e-5'], init_from: results/transfer/s3-nervenet}
  - {name: s4-ft-mlpaa-lowlr, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'ppo.lr=3.0e-5'], init_from: results/transfer/init/s4-mlpaa}
  - {name: s4-ft-mlpp-lowlr, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'ppo.lr=3.0e-5'], init_from: results/transfer/init/s4-mlpp}
  - {name: s4-ft-nervenet-std, config: configs/snake3_nervenet.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'train.init_fresh=[log_std]'], init_from: results/transfer/s3-nervenet}
  - {name: s4-ft-mlpaa-std, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'train.init_fresh=[log_std]'], init_from: results/transfer/init/s4-mlpaa}
  - {name: s4-ft-mlpp-std, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000', 'ppo.value_warmup_iterations=10', 'train.init_fresh=[log_std]'], init_from: results/transfer/init/s4-mlpp}
  - {name: c8-ft-nervenet, config: configs/centipede6_nervenet.yaml, seed: 0, overrides: ['env.walkers=[Centipede-8]', 'train.total_steps=1000000', 'ppo.value_warmup_iterations=10', 'train.init_fresh=[log_std]', 'model.role_embedding=true'], init_from: results/transfer/c6-nervenet-roles}
  - {name: c8-ft-mlpaa, config: configs/centipede6_mlp.yaml, seed: 0, overrides: ['env.walkers=[Centipede-8]', 'train.total_steps=1000000', 'ppo.value_warmup_iterations=10', 'train.init_fresh=[log_std]'], init_from: results/transfer/init/c8-mlpaa}
  - {name: c8-ft-mlpp, config: configs/centipede6_mlp.yaml, seed: 0, overrides: ['env.walkers=[Centipede-8]', 'train.total_steps=1000000', 'ppo.value_warmup_iterations=10', 'train.init_fresh=[log_std]'], init_from: results/transfer/init/c8-mlpp}
  - {name: s4-ft-nervenet, config: configs/snake3_nervenet.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000'], init_from: results/transfer/s3-nervenet}
  - {name: s4-ft-mlpaa, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000'], init_from: results/transfer/init/s4-mlpaa}
  - {name: s4-ft-mlpp, config: configs/snake3_mlp.yaml, seed: 0, overrides: ['env.walkers=[Snake-4]', 'train.total_steps=500000'], init_from: results/transfer/init/s4-mlpp}
