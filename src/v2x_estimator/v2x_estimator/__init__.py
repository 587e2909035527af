"""Channel-parameter estimation (SA-CPD and ML) and estimator_node."""
