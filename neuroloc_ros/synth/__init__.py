"""Synthetic 7-Scenes-like indoor scenes: procedural room, smooth camera paths, a CPU ray caster."""
