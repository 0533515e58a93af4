"""Simulated twins of the hardware: plant, CiA 402 drive nodes, endoscope camera."""
