"""bayesgrasp.sim."""
