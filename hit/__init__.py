"""hit: the HiT (S) model, its training, and the datasets.

Import discipline: ``hit.errors``, ``hit.schema`` and everything under ``hit.data``
use numpy only, so the runtime (``edge``, ``transports``) may import them without
pulling in torch. Only ``hit.model`` and ``hit.train`` (and modules named in their
docstrings) import torch.
"""
