"""Baselines' training: MAML and AnyCar (paper §V-B, docs/protocol.md §9), and the dynamic bicycle fit (docs/protocol.md §12).
May import ``kinofleet.fleet`` and everything below it; never ``adapt`` (CAR), ``control``, ``methods`` or anything above.

From Scratch and Mobility Neighbours are plain kinodynamics models (:mod:`kinofleet.models.kinodynamics`).
"""
