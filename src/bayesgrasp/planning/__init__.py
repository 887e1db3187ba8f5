"""bayesgrasp.planning."""
