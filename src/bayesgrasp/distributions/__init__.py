"""bayesgrasp.distributions."""
