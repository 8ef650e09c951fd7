# The transformer's study (issue 32, §3): the Table 2 runs (multi-task on the five walkers, 5M steps,
# seeds 0 and 1; single-task, 1M steps on each walker). Its transfer sources are in
# configs/campaigns/transfer_transformer.yaml, beside the transfer study's runs.
#   python tools/campaign.py run configs/campaigns/transformer.yaml --jobs 2
# est_sps: tools/bench_models.py's 457 env steps/s for the multi-task setting (0.86x NerveNet's) on the
# 2-vCPU AMD EPYC; the others NerveNet's rates times 0.86 until a run has measured its own.
results_dir: results/transformer
runs:
  - {name: mt-transformer-s0, config: configs/transformer_multitask.yaml, seed: 0, est_sps: 340}
  - {name: st-transformer-HalfHumanoid, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]'], est_sps: 340}
  - {name: st-transformer-Hopper, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Hopper]'], est_sps: 340}
  - {name: st-transformer-Horse, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Horse]'], est_sps: 340}
  - {name: mt-transformer-s1, config: configs/transformer_multitask.yaml, seed: 1, est_sps: 340}
  - {name: st-transformer-Ostrich, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Ostrich]'], est_sps: 340}
  - {name: st-transformer-Wolf, config: configs/transformer_single.yaml, seed: 0, overrides: ['env.walkers=[Wolf]'], est_sps: 340}
