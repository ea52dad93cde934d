"""Every model class (paper MLP, plain and history MLPs, encoder, AnyCar, bicycle), predictors, the metric, folder loading.
May import only ``kinofleet.data``, ``.training``, ``.backends``, ``.errors``, ``._version``; never ``sim`` or anything above."""
