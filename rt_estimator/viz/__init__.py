"""Seeing it: plots of runs, evaluations, live demos and control."""
