"""crguard.estimators."""
