# The physical profile: the paper's physical experiment (§V-D, Table V and its latent-space figure)
# rebuilt in simulation, docs/protocol.md §11. Three training embodiments (four-wheeled, rear-right
# wheel removed, tracked) with 750 s of driving each, and the new heavy-payload vehicle with 45 s
# of adaptation data; every configuration is unknown, so the encoder runs unconditionally. From
# Scratch trains on 750 s of the new vehicle, as in the paper.
name: physical
description: the paper's physical experiment (embodiments, configuration unknown) rebuilt in simulation
seeds: 1
fleet:
  vehicles: physical-train     # four-wheeled, wheel-removed, tracked (kinofleet.data.vehicle.PHYSICAL_TRAIN)
  trajectories: 30             # x 25 s = 750 s per embodiment
  duration_s: 25.0
  seed: 0
new:
  vehicles: physical-new       # heavy-payload
  adapt_trajectories: 3        # x 15 s = 45 s
  scratch_trajectories: 50     # x 15 s = 750 s for From Scratch
  test_trajectories: 10        # held out, after the scratch trajectories
  duration_s: 15.0
  seed: 1
knowledge_base:
  encoder: quick               # three vehicles: the 600-iteration budget
  model_steps: 3000            # the paper's
  seed: 0
scratch:
  steps: 3000
adaptation:
  steps: 2000                  # the paper's
  batch: 256
baselines:                     # Table V's MAML (3) and AnyCar (3) rows
  maml: quick
  anycar: quick
evaluation:
  horizon: 16
  stride: 2
  min_start: 100
tables:
  V: [heavy-payload]
