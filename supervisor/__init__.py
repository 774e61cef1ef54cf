"""crguard.supervisor."""
