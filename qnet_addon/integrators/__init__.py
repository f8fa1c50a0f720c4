"""Optical depth integrators: the exact DDA, the fixed-step baselines, and Q-Net's closed form."""
