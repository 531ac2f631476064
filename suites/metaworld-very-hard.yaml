# Seo et al. 2022's very hard split (all 5 are in the paper).
description: Meta-World very hard tasks of the paper
groups:
  very-hard:
    - metaworld-shelf-place
    - metaworld-disassemble
    - metaworld-stick-pull
    - metaworld-stick-push
    - metaworld-pick-place-wall
