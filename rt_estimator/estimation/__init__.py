"""Estimation without the bus: configuration, frame intake and calibration, the estimator."""
