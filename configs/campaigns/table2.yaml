# The paper's Table 2 (multi-task / single-task return) and Table 3 (robustness) campaign at its budget:
# 1M environment steps per walker, the shipped configs unchanged. Runs are walked in this order:
#   python tools/campaign.py run configs/campaigns/table2.yaml --jobs 2   # start or continue
#   python tools/campaign.py status configs/campaigns/table2.yaml         # steps, returns, time left
# est_sps: 1-process, 1-thread steps/s measured on a 2-vCPU AMD EPYC (issue 17), used for the time left
# until a run has measured its own.
results_dir: results/table2
commit: 69e3fac21cc35eaa47bd614d20a48c49aede61c6  # every run trains with this code (the commit the campaign began on)
runs:
  - {name: mt-nervenet-s0, config: configs/nervenet_multitask.yaml, seed: 0, est_sps: 404}
  - {name: mt-mlp-sharing-s0, config: configs/mlp_sharing_multitask.yaml, seed: 0, est_sps: 2413}
  - {name: st-mlp-HalfHumanoid, config: configs/mlp_single.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]'], est_sps: 1089}
  - {name: st-mlp-Hopper, config: configs/mlp_single.yaml, seed: 0, overrides: ['env.walkers=[Hopper]'], est_sps: 1089}
  - {name: st-mlp-Horse, config: configs/mlp_single.yaml, seed: 0, overrides: ['env.walkers=[Horse]'], est_sps: 1089}
  - {name: st-mlp-Ostrich, config: configs/mlp_single.yaml, seed: 0, overrides: ['env.walkers=[Ostrich]'], est_sps: 1089}
  - {name: st-mlp-Wolf, config: configs/mlp_single.yaml, seed: 0, overrides: ['env.walkers=[Wolf]'], est_sps: 1089}
  - {name: mt-mlp-sharing-s1, config: configs/mlp_sharing_multitask.yaml, seed: 1, est_sps: 2413}
  - {name: mt-treenet-s0, config: configs/treenet_multitask.yaml, seed: 0, est_sps: 1109}
  - {name: mt-mlp-aggregation-s0, config: configs/mlp_aggregation_multitask.yaml, seed: 0, est_sps: 2000}
  - {name: st-nervenet-HalfHumanoid, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]'], est_sps: 397}
  - {name: st-nervenet-Hopper, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Hopper]'], est_sps: 397}
  - {name: mt-nervenet-s1, config: configs/nervenet_multitask.yaml, seed: 1, est_sps: 404}
  - {name: st-nervenet-Horse, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Horse]'], est_sps: 397}
  - {name: st-nervenet-Ostrich, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Ostrich]'], est_sps: 397}
  - {name: st-nervenet-Wolf, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Wolf]'], est_sps: 397}
