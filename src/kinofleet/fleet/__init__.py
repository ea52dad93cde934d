"""The fleet's knowledge: encoder training, the mobility latent space and neighbours, the
knowledge base, the out-of-distribution verdict, the per-vehicle models and scoring a model folder.
Imports :mod:`kinofleet.models` and below."""
