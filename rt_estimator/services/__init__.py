"""Services: the long-running processes on the bus (daemon, recorder, actuator, twin, demo)."""
