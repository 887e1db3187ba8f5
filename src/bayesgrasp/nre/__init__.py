"""bayesgrasp.nre."""
