# A measurement for the Table 2 campaign (issue 17): the paper adapted the learning rate to a target KL
# of 0.01, while the shipped configs anneal it linearly (their target_kl then does nothing). The
# multi-task NerveNet of configs/campaigns/table2.yaml runs at a mean per-update KL of 0.026-0.036 from
# 0.7M steps on (MLP Sharing: 0.010-0.014), so this run trains the same NerveNet, same seed and same
# code, with `ppo.lr_schedule=kl_adaptive`, and is compared with table2's mt-nervenet-s0 at equal steps.
# Finished (5M steps): it ended 5.5% below the linear schedule on the five-walker mean, so the shipped
# configs stay as they are (docs/RESULTS.md). Rerun or continue it with
#   python tools/campaign.py run configs/campaigns/table2_kl.yaml
# The single-task NerveNet runs with the same rule (issue 32): the linear single-task NerveNet updates at a
# mean KL of 0.048-0.095 (the single-task MLP: 0.013-0.020) and stalls, so Table 2's single-task
# denominators are rebuilt with both schedules; each walker's ratio divides by the better of the two.
results_dir: results/table2_kl
commit: 69e3fac21cc35eaa47bd614d20a48c49aede61c6  # table2's code
runs:
  - {name: mt-nervenet-kl-s0, config: configs/nervenet_multitask.yaml, seed: 0, overrides: ['ppo.lr_schedule=kl_adaptive'], est_sps: 404}
  - {name: st-nervenet-kl-Ostrich, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Ostrich]', 'ppo.lr_schedule=kl_adaptive'], est_sps: 397}
  - {name: st-nervenet-kl-HalfHumanoid, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]', 'ppo.lr_schedule=kl_adaptive'], est_sps: 397}
  - {name: st-nervenet-kl-Hopper, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Hopper]', 'ppo.lr_schedule=kl_adaptive'], est_sps: 397}
  - {name: st-nervenet-kl-Horse, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Horse]', 'ppo.lr_schedule=kl_adaptive'], est_sps: 397}
  - {name: st-nervenet-kl-Wolf, config: configs/nervenet_single.yaml, seed: 0, overrides: ['env.walkers=[Wolf]', 'ppo.lr_schedule=kl_adaptive'], est_sps: 397}
