"""crguard.drivers."""
