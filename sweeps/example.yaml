# A small robustness sweep (see hil/sweep/matrix.py for the format): the paper's case 1 on the
# idealised and the realistic plant, ABLF against PID, with the true plate 30 % heavier
# than the ECU's nominal model on half the grid, and seeded spring and friction spread.
# 2 scenarios x 2 laws x 2 grid points x 3 draws = 24 trials.
name: example
seed: 2026
scenarios: [../scenarios/case1.yaml, ../scenarios/realistic/case1.yaml]
laws: [ablf, pid]
trials: 3
duration_s: 0.5
grid:
  plant.params.inertia_kg_m2: [0.00115, 0.0015]
random:
  plant.params.spring_stiffness_nm_per_rad: {dist: uniform, spread: 0.2}
  plant.params.friction_coulomb_nm: {dist: normal, spread: 0.1}
