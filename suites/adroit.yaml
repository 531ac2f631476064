# hammer, door, pen: gymnasium-robotics AdroitHand{Hammer,Door,Pen}-v1; demos from the DAPG experts.
description: Adroit hand tasks of the paper (AdroitHand*-v1, DAPG experts)
groups:
  adroit:
    - adroit-hammer
    - adroit-door
    - adroit-pen
