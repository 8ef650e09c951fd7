# DIAYN's runs (issue 31): 20 skills on Hopper and on HalfHumanoid with an MLP actor, 1M steps each.
#   python tools/campaign.py run configs/campaigns/skills.yaml --jobs 2
# est_sps: SAC's 65 env steps/s (tools/bench_sac.py) less the discriminator's step, an estimate until
# a run has measured its own. Replay buffers are saved beside each checkpoint (replay/, ignored by git).
results_dir: results/skills
runs:
  - {name: diayn-mlp-Hopper, config: configs/diayn_hopper.yaml, seed: 0, est_sps: 55}
  - {name: diayn-mlp-HalfHumanoid, config: configs/diayn_hopper.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]'], est_sps: 55}
