"""Pipeline harness, MCAP recorder and player, scoring and Monte Carlo study."""
