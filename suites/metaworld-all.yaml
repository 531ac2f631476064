# easy 28, medium 11, hard 6, very hard 5: the paper's 34 plus the 16 tasks FlowPolicy/MP1 did not ship.
description: All 50 Meta-World v3 tasks (Seo et al. 2022 split)
groups:
  easy:
    - metaworld-button-press
    - metaworld-button-press-topdown
    - metaworld-button-press-topdown-wall
    - metaworld-button-press-wall
    - metaworld-coffee-button
    - metaworld-dial-turn
    - metaworld-door-close
    - metaworld-door-lock
    - metaworld-door-open
    - metaworld-door-unlock
    - metaworld-drawer-close
    - metaworld-drawer-open
    - metaworld-faucet-close
    - metaworld-faucet-open
    - metaworld-handle-press
    - metaworld-handle-press-side
    - metaworld-handle-pull
    - metaworld-handle-pull-side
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
  medium:
    - metaworld-basketball
    - metaworld-bin-picking
    - metaworld-box-close
    - metaworld-coffee-pull
    - metaworld-coffee-push
    - metaworld-hammer
    - metaworld-peg-insert-side
    - metaworld-push-wall
    - metaworld-soccer
    - metaworld-sweep
    - metaworld-sweep-into
  hard:
    - metaworld-assembly
    - metaworld-hand-insert
    - metaworld-pick-out-of-hole
    - metaworld-pick-place
    - metaworld-push
    - metaworld-push-back
  very-hard:
    - metaworld-shelf-place
    - metaworld-disassemble
    - metaworld-stick-pull
    - metaworld-stick-push
    - metaworld-pick-place-wall
