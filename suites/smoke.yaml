# Quick for both families' experts and renderers; not a benchmark.
description: One quick task per family, for checking a sweep end to end
tasks:
  - metaworld-drawer-close
  - adroit-door
