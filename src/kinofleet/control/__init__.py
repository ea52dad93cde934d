"""Driving with any model (a :class:`~kinofleet.models.predictors.Predictor`): paths, MPPI, the closed loop, ONNX export.
May import ``kinofleet.models``, ``.sim``, ``.data``, ``.training``, ``.backends``, ``.errors``, ``._version``; never ``fleet`` or above."""
