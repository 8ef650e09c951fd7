# A measurement for the Table 2 campaign (issue 17): the paper adapted the learning rate to a target KL
# of 0.01, while the shipped configs anneal it linearly (their target_kl then does nothing). The
# multi-task NerveNet of configs/campaigns/table2.yaml runs at a mean per-update KL of 0.026-0.036 from
# 0.7M steps on (MLP Sharing: 0.010-0.014), so this run trains the same NerveNet, same seed and same
# code, with `ppo.lr_schedule=kl_adaptive`, and is compared with table2's mt-nervenet-s0 at equal steps.
# Finished (5M steps): it ended 5.5% below the linear schedule on the five-walker mean, so the shipped
# configs stay as they are (docs/RESULTS.md). Rerun or continue it with
#   python tools/campaign.py run configs/campaigns/table2_kl.yaml
results_dir: results/table2_kl
commit: 69e3fac21cc35eaa47bd614d20a48c49aede61c6  # table2's code
runs:
  - {name: mt-nervenet-kl-s0, config: configs/nervenet_multitask.yaml, seed: 0, overrides: ['ppo.lr_schedule=kl_adaptive'], est_sps: 404}
