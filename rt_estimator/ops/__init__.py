"""Running the services for months: systemd notify and watchdog, logs, retention, metrics."""
