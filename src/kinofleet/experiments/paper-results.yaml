# The paper's reported numbers (rollout MSE, mean ± std), for comparison beside ours. From
# the CAR paper (its Tables I-V). Tables II-IV are on the second new vehicle
# [0.6, 0.7, 0.8] (their CAR row is Table I's 0.734).
I:
  new1: {car: [0.632, 0.825], neighbors: [[0.0114, 1.261, 1.117]], scratch: [0.173, 0.251]}
  new2: {car: [0.734, 0.730], neighbors: [[0.0752, 2.241, 1.857], [0.8167, 3.305, 2.811]], scratch: [0.569, 0.775]}
  new3:
    car: [0.696, 0.972]
    neighbors: [[0.4402, 0.894, 0.722], [0.5402, 1.938, 3.110], [0.6123, 2.495, 2.680]]
    scratch: [0.222, 0.241]
II:
  car-3: [0.734, 0.730]
  maml-3: [3.507, 7.582]
  maml-400: [1.329, 2.412]
  anycar-3: [1.299, 1.535]
  anycar-400: [0.929, 1.089]
III:
  car: [0.734, 0.730]
  wo-MN: [1.674, 2.791]
  wo-WD: [1.729, 2.554]
  wo-WL: [1.034, 1.367]
  wo-GR: [1.173, 1.333]
IV:
  conditional: [0.734, 0.730]
  unconditional: [1.043, 1.242]
  simple: [1.797, 4.033]
V:  # the physical experiment (heavy-payload vehicle); the paper names its neighbours only in the latent figure
  heavy-payload:
    car: [0.144, 0.186]
    neighbors: [[null, 0.151, 0.184], [null, 0.247, 0.188]]
    scratch: [0.111, 0.195]
    neighbor_names: [four-wheeled, wheel-removed]  # the paper's: Four-Wheeled and Rear-Right-Wheel-Removed
