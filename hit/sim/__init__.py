"""SUMO scenes with heterogeneous, labelled drivers (``hit-edge sim``). numpy-only; needs the ``sim`` extra."""
