"""The fleet's knowledge: encoder training, latent space and neighbours, knowledge base, OOD verdict, per-vehicle models, scoring.
May import ``kinofleet.models``, ``.sim``, ``.data``, ``.training``, ``.backends``, ``.errors``, ``._version``; nothing above."""
