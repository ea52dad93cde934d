# The quick profile: the paper's experiments (docs/protocol.md §10) scaled down to finish in a few minutes on
# 2 CPU cores. Same fleets, same methods, same tables; fewer trajectories and training steps, so
# the numbers are noisier than the paper profile's. `kinofleet demo` runs it restricted to one new
# vehicle: Table I (CAR, its neighbours, From Scratch) and kinofleet's row of the beyond table.
name: quick
description: paper experiments scaled down to a few minutes on 2 cores
seeds: 1                       # seeds of the cells (method x vehicle x seed); --seeds overrides
fleet:                         # the training fleet (knowledge base)
  vehicles: paper-train        # a named fleet or a fleet YAML file
  trajectories: 10             # per vehicle
  duration_s: 20.0
  seed: 0
new:                           # the new vehicles
  vehicles: paper-new
  adapt_trajectories: 3        # the few trajectories CAR, MAML(3) and AnyCar(3) see
  scratch_trajectories: 40     # From Scratch and the "400"-trajectory baselines (paper: 400)
  test_trajectories: 8         # held out, after the scratch trajectories; every method is scored on them
  duration_s: 20.0
  seed: 1
knowledge_base:
  encoder: quick               # encoder budget (kinofleet.fleet.encoder_training.PROFILES)
  model_steps: 400             # training steps of each neighbour model (paper: 3000)
  seed: 0
scratch:
  steps: 400                   # From Scratch training steps (early stopping on 10 % held out)
adaptation:
  steps: 300                   # CAR gradient steps (paper: 2000)
  batch: 256
baselines:
  maml: quick                  # kinofleet.baselines.maml.PROFILES
  anycar: quick                # kinofleet.baselines.anycar.PROFILES
evaluation:
  horizon: 16
  stride: 4                    # windows start every 4 steps (paper profile: every step)
  min_start: 100               # 5 s of history before each window (AnyCar's), for every method
tables:                        # new vehicles of each table (paper: Table I all three, II-IV the second)
  I: [new1, new2, new3]
  II: [new2]
  III: [new2]
  IV: [new2]
  beyond: [new1, new2, new3]   # beyond the paper: kinofleet, CAR, AnyCar, MAML, bicycle (3 traj.), best neighbour, From Scratch
closed_loop:                   # the new vehicles' models driving with MPPI (docs/deployment.md); seed 0 of each cell
  vehicles: [new2]
  paths: [figure8]             # of figure8, oval, slalom
  speed: 5.0                   # m/s
  size: 6.0                    # m, circle radius of figure8 and oval
  samples: 256                 # MPPI samples per step (paper profile: 1024)
  horizon: 16                  # MPPI horizon, steps
  seed: 0                      # controller seed
  risk: 1.0                    # kinofleet's model also drives penalising its predicted spread (MPPI risk)
online:                        # issue 24: new3 changes while it drives: its model static, online, and a reference
  vehicle: new3                # adapted offline on 3 trajectories of the changed vehicle (docs/deployment.md)
  scenarios: [payload, low-grip, prior]
  path: oval                   # a closed path (laps)
  speed: 6.0                   # m/s: where the payload matters (docs/decisions.md "Online adaptation")
  size: 6.0                    # m
  laps: 4
  samples: 256                 # MPPI samples per step
  horizon: 16                  # MPPI horizon, steps
  seed: 0                      # controller seed
  change_at: 5.0               # s: the payload is loaded during the first lap
  period: 4.0                  # s between online updates
  controller_seeds: 3          # drives per row: controller (and learner) seeds 0-2
  grip: 0.7                    # low-grip: the tires' friction on 25-60 % of each lap, a multiple of theirs
