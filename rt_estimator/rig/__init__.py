"""Motion-capture bridges: a capture system's stream → rig frames and per-pouch frames."""
