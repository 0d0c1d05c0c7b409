"""Offline: segments of recordings, training, evaluation, the paper protocol, simulations."""
