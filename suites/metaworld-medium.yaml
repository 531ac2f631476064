# Seo et al. 2022's medium split restricted to the 34 tasks FlowPolicy/MP1 ship.
description: Meta-World medium tasks of the paper
groups:
  medium:
    - metaworld-coffee-pull
    - metaworld-hammer
    - metaworld-peg-insert-side
    - metaworld-soccer
