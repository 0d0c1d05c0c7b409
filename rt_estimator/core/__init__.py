"""The numerical core: geometry, metrics, reservoir, readout, model file, per-frame kernel."""
