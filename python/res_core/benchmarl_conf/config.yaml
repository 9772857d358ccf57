# BenchMARL's own config.yaml, with res_core's algorithms (resqmix, resvdn) beside BenchMARL's:
#   python -m res_core.benchmarl algorithm=resqmix task=vmas/balance
defaults:
  - experiment: base_experiment
  - algorithm: ???
  - task: ???
  - model: layers/mlp
  - model@critic_model: layers/mlp
  - _self_

hydra:
  searchpath:
    - pkg://benchmarl.conf

seed: 0
