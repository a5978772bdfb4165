"""delayfleet."""
