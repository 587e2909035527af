# v2x-sweep config/sweeps/gate_and_mode.yaml: an explicit list of cells (not a product): the
# paper's estimator (sa-cpd) and ours (ml), each at two gate probabilities.
name: gate_and_mode
params: ../intersection.yaml
runs: 20
cells:
  - {estimator.mode: ml, tracker.gate_probability: 0.99}
  - {estimator.mode: ml, tracker.gate_probability: 0.999}
  - {estimator.mode: sa-cpd, tracker.gate_probability: 0.99}
  - {estimator.mode: sa-cpd, tracker.gate_probability: 0.999}
