"""Recordings: MCAP writing, recovery, reading and replay."""
