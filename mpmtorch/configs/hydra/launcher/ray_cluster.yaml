# hydra/launcher=ray_cluster: every job of a sweep becomes a Ray task on a running Ray cluster (the Hydra Ray
# launcher, `pip install 'mpmtorch[ray]'`). Point it at the head node:
#   mpmtorch-morph -m hydra/launcher=ray_cluster hydra.launcher.ray.init.address=HEAD:6379 optim=algorithm1,adam
# Every node must import the same mpmtorch (installed there, or PYTHONPATH in the environment of `ray start`) and see
# the sweep directory (output_root on a shared filesystem), since each job writes its run directory where it runs.
defaults:
  - ray
  - _self_

ray:
  init:
    address: ${oc.env:RAY_ADDRESS,auto}
    # hydra-ray-launcher 1.2.2 adds object_store_memory=75 MB to every ray.init, which Ray refuses when it connects
    # to an existing cluster (facebookresearch/hydra#2893); null leaves the cluster's own setting.
    object_store_memory: null
  remote:
    # One CPU per job: a morph job runs its torch ops on sim.threads threads (default: all of the job's CPUs).
    num_cpus: 1
