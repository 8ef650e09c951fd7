# The transformer's transfer sources (issue 32, §3), beside the transfer study's runs so that
# tools/transfer.py finds them: Centipede-6 with the joint-role embedding the Centipede columns
# adopted (2M steps) and Snake-3 (1M), at the transfer configs' settings. Their zero-shot cells:
#   python tools/transfer.py zero-shot --method transformer_roles --method transformer
#   python tools/campaign.py run configs/campaigns/transfer_transformer.yaml --jobs 2
# est_sps: NerveNet's rates on these bodies times 0.86 (tools/bench_models.py) until a run has measured its own.
results_dir: results/transfer
runs:
  - {name: c6-transformer-roles, config: configs/centipede6_transformer.yaml, seed: 0, overrides: ['model.role_embedding=true'], est_sps: 300}
  - {name: s3-transformer, config: configs/snake3_transformer.yaml, seed: 0, est_sps: 340}
