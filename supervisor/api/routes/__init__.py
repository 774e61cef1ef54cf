"""One router per REST resource, each with its own prefix and tag."""
