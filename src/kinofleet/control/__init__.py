"""Driving with any model: reference paths, MPPI path tracking, the closed loop in the simulator
and ONNX export. Works on any :class:`~kinofleet.models.predictors.Predictor`; imports no method,
adaptation or experiment."""
