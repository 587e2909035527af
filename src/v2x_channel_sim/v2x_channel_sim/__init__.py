"""Scene, exact image-method ray tracer, OFDM round-trip observations, channel_sim_node."""
