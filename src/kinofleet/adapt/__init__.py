"""Adapting to a new vehicle: CAR (paper §III-C, §III-D), kinofleet's fleet-pretrained MLP, the history MLP's training.
May import ``kinofleet.fleet`` and everything below it; never its siblings ``baselines`` and ``control``, nor anything above."""
