# offpolicy train: the embedded default job, SAC on Pendulum-v1 in the machine's collection shape, a few minutes on 2 cores.
# The values are the defaults of pipeline/config.py's dataclasses (`offpolicy train --help` lists them
# with their reasons); each algo option adds its own from pipeline/algos.py. This file chooses the
# groups' options; a YAML file under configs/<group>/ adds one (for example configs/algo/mine.yaml).
defaults:
  - schema
  - algo: sac
  - collector: default
  - replay: default
  - logger: default
  - ray: default
  - _self_
