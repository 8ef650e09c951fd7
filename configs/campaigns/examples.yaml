# Example runs shipped with the docs, queued behind the paper's campaign:
#   python tools/campaign.py run configs/campaigns/table2.yaml configs/campaigns/examples.yaml --jobs 2
# Each new run trains from the commit at HEAD when it starts (recorded in its campaign.json).
results_dir: results/examples
runs:
  # docs/custom-bodies.md: a single-task NerveNet on gymnasium's Ant, with the Ant's own task options.
  - name: ant-nervenet
    config: configs/examples/ant_nervenet.yaml
    seed: 0
    est_sps: 400
