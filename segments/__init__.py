"""crguard.segments."""
