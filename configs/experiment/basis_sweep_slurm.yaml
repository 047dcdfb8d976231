# @package _global_
# The paper's basis-count ablation (Figure 13) on a SLURM cluster, one SLURM job per value
# (hydra-submitit-launcher; pip install "svflash[cluster]"):
#   svflash run -m +experiment=basis_sweep_slurm capture=/shared/DIR output=/shared/OUT \
#       hydra.launcher.partition=PARTITION
# capture and output must lie on a filesystem every node sees (svflash makes them absolute);
# each job writes OUT/<n>_<overrides>/ and SLURM's logs under OUT/.submitit/. Then
#   svflash sweep-report OUT
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      brdf.num_basis: 1,2,3,5,7,9,13
  launcher:
    timeout_min: 240         # 200-400 photos of 2 MP take about an hour per job on 8 cores
    cpus_per_task: 8
    mem_gb: 32
    nodes: 1
    tasks_per_node: 1
    array_parallelism: 7     # all jobs at once
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
