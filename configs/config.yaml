# The root config of `svflash run`. Stage groups: one per kind; every registered stage is an
# option of its kind's group (see `svflash plugins`), `none` skips a kind.
defaults:
  - svflash_schema
  - _self_
  - init: auto
  - observe: pyrender
  - brdf: free_diffuse
  - weights: qp
  - normals: lsq
  - geometry: nehab

capture: ???
output: ???

hydra:
  run:
    dir: ${output}
  sweep:
    dir: ${output}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    name: svflash
    chdir: false
    config:
      override_dirname:
        exclude_keys: [capture, output, json]
