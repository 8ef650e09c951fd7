# The transformer's study (issue 32, §3): the Table 2 runs (multi-task on the five walkers, 5M steps,
# seeds 0 and 1; single-task, 1M steps on each walker) and the transfer sources (Centipede-6 with the
# joint-role embedding the Centipede columns adopted, 2M steps; Snake-3, 1M).
#   python tools/campaign.py run configs/campaigns/transformer.yaml --jobs 2
# est_sps: tools/bench_models.py's 457 env steps/s for the multi-task setting (0.86x NerveNet's) on the
# 2-vCPU AMD EPYC; the others NerveNet's rates times 0.86 until a run has measured its own.
results_dir: results/transformer
runs:
  - {name: mt-transformer-s0, config: configs/transformer_multitask.yaml, seed: 0, est_sps: 340}
  - {name: st-transformer-HalfHumanoid, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]'], est_sps: 340}
  - {name: c6-transformer-roles, config: configs/centipede6_transformer.yaml, seed: 0, overrides: ['model.role_embedding=true'], est_sps: 300}
  - {name: st-transformer-Hopper, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Hopper]'], est_sps: 340}
  - {name: st-transformer-Horse, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Horse]'], est_sps: 340}
  - {name: mt-transformer-s1, config: configs/transformer_multitask.yaml, seed: 1, est_sps: 340}
  - {name: st-transformer-Ostrich, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Ostrich]'], est_sps: 340}
  - {name: st-transformer-Wolf, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Wolf]'], est_sps: 340}
  - {name: s3-transformer, config: configs/snake3_transformer.yaml, seed: 0, est_sps: 340}
