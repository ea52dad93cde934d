"""Adapting to a new vehicle: CAR (weighted aggregation, weighted loss, GEM; paper §III-D),
kinofleet's fleet-pretrained MLP with rehearsal, and the history MLP's training. Imports
:mod:`kinofleet.fleet` and below; never the baselines, methods, experiments or CLI."""
