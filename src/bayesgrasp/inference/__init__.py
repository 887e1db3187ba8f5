"""bayesgrasp.inference."""
