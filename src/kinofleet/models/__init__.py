"""Every model class (the paper's MLP, the plain and history MLPs, the mobility encoder, AnyCar's
transformer, the bicycle), the predictor interface, the metric and loading any model folder.
Imports :mod:`kinofleet.data` and :mod:`kinofleet.training`; never the fleet, adaptation, methods,
experiments or CLI."""
