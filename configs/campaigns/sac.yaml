# SAC's learning check (issue 30): mtnerve's SAC with SB3's settings on the walkers, and one graph
# actor over two walkers. Queued behind the KL-adaptive single-task NerveNet runs:
#   python tools/campaign.py run configs/campaigns/table2_kl.yaml configs/campaigns/sac.yaml --jobs 2
# est_sps: tools/bench_sac.py on the 2-vCPU AMD EPYC, idle (65 env steps/s, one update per env step);
# the graph actor's estimated from a 1.8k-step probe beside two training runs (about 9 at one update
# per env step; its config takes one per 4). Each run's replay buffer
# is saved beside its checkpoint (replay/, ignored by git): a resume on a fresh clone refills it.
results_dir: results/sac
runs:
  - {name: sac-mlp-Hopper, config: configs/sac_single.yaml, seed: 0, overrides: ['env.walkers=[Hopper]'], est_sps: 60}
  - {name: sac-mlp-HalfHumanoid, config: configs/sac_single.yaml, seed: 0, overrides: ['env.walkers=[HalfHumanoid]'], est_sps: 60}
  - {name: sac-nervenet-Hopper-HalfHumanoid, config: configs/sac_nervenet_multitask.yaml, seed: 0, est_sps: 30}
