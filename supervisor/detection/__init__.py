"""The detection study: the service's estimator, contact and policy stages over a batched,
perturbed, moving plant (``crguard study detection``)."""
