"""The methods: the registry (name -> objective class and defaults), the Objective base class, the MeanFlow core
with OMP's directional alignment and dispersive terms. The baselines' objectives live in the top-level
`baselines` package and are registered in `registry` like OMP's."""
