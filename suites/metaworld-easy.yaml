# Seo et al. 2022's easy split restricted to the 34 tasks FlowPolicy/MP1 ship (omp_bench/tasks.py).
description: Meta-World easy tasks of the paper
groups:
  easy:
    - metaworld-button-press
    - metaworld-button-press-wall
    - metaworld-dial-turn
    - metaworld-door-close
    - metaworld-door-open
    - metaworld-door-unlock
    - metaworld-drawer-close
    - metaworld-faucet-close
    - metaworld-faucet-open
    - metaworld-handle-press
    - metaworld-handle-pull
    - metaworld-lever-pull
    - metaworld-plate-slide
    - metaworld-plate-slide-back
    - metaworld-plate-slide-back-side
    - metaworld-plate-slide-side
    - metaworld-reach
    - metaworld-reach-wall
    - metaworld-window-close
    - metaworld-window-open
    - metaworld-peg-unplug-side
