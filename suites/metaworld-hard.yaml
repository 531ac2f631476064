# Seo et al. 2022's hard split restricted to the 34 tasks FlowPolicy/MP1 ship.
description: Meta-World hard tasks of the paper
groups:
  hard:
    - metaworld-assembly
    - metaworld-hand-insert
    - metaworld-pick-place
    - metaworld-push
