"""Drivers behind small protocols (arm, camera); each simulated driver sits beside its real twin."""
