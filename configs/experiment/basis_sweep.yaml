# @package _global_
# The paper's basis-count ablation (Figure 13): run with
#   svflash run -m +experiment=basis_sweep capture=DIR output=DIR
defaults:
  - override /hydra/launcher: joblib

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      brdf.num_basis: 1,2,3,5,7,9,13
  launcher:
    n_jobs: 2
