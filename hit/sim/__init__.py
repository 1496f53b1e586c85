"""SUMO scenes with heterogeneous, labelled drivers (``hit-edge sim``): two fixed layouts and four
randomized layout families (``hit.sim.families``). numpy-only; needs the ``sim`` extra. Users' guide:
docs/sim.md."""
