# The paper profile: docs/protocol.md §10 at full size on 2 CPU cores — eight training vehicles x 400
# trajectories, the new vehicles with 3 adaptation / 400 From Scratch trajectories and separate
# test trajectories, the paper's adaptation settings (2000 steps), the encoder budget of docs/protocol.md §4
# (docs/encoder-budget.md; `--encoder paper-gpu` style budgets belong to a GPU machine).
name: paper
description: docs/protocol.md §10 at full size (2-core CPU budget)
seeds: 1
fleet:
  vehicles: paper-train
  trajectories: 400
  duration_s: 20.0
  seed: 0
new:
  vehicles: paper-new
  adapt_trajectories: 3
  scratch_trajectories: 400
  test_trajectories: 40
  duration_s: 20.0
  seed: 1
knowledge_base:
  encoder: paper
  model_steps: 3000
  seed: 0
scratch:
  steps: 3000
adaptation:
  steps: 2000
  batch: 256
baselines:
  maml: paper
  anycar: paper
evaluation:
  horizon: 16
  stride: 1
  min_start: 100
tables:
  I: [new1, new2, new3]
  II: [new2]
  III: [new2]
  IV: [new2]
  beyond: [new1, new2, new3]   # beyond the paper: kinofleet, CAR, AnyCar, MAML, bicycle (3 traj.), best neighbour, From Scratch
closed_loop:                   # the new vehicles' models driving with MPPI (docs/deployment.md); seed 0 of each cell
  vehicles: [new1, new2, new3]
  paths: [figure8, oval, slalom]
  speed: 5.0                   # m/s
  size: 6.0                    # m, circle radius of figure8 and oval
  samples: 1024                # MPPI samples per step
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
  samples: 1024                # MPPI samples per step
  horizon: 16                  # MPPI horizon, steps
  seed: 0                      # controller seed
  change_at: 5.0               # s: the payload is loaded during the first lap
  period: 4.0                  # s between online updates
  grip: 0.7                    # low-grip: the tires' friction on 25-60 % of each lap, a multiple of theirs
