# The main table's columns: Adroit hammer/door/pen and the Meta-World groups; its Average is the
# task-weighted mean over these 37 tasks.
description: "The paper's 37 tasks: 3 Adroit + 34 Meta-World"
groups:
  adroit:
    - adroit-hammer
    - adroit-door
    - adroit-pen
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
  medium:
    - metaworld-coffee-pull
    - metaworld-hammer
    - metaworld-peg-insert-side
    - metaworld-soccer
  hard:
    - metaworld-assembly
    - metaworld-hand-insert
    - metaworld-pick-place
    - metaworld-push
  very-hard:
    - metaworld-shelf-place
    - metaworld-disassemble
    - metaworld-stick-pull
    - metaworld-stick-push
    - metaworld-pick-place-wall
