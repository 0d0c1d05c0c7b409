"""rt_estimator: a streaming, real-time state estimator for liquid phase-change pouch actuators."""

__version__ = "0.1.0"
