"""The paper's learned baselines (paper §VI, docs/protocol.md §9): MAML and AnyCar.

From Scratch and Mobility Neighbours are plain kinodynamics models (:mod:`kinofleet.models.kinodynamics`);
the two meta-/pre-trained baselines live here, each in its own module.
"""
