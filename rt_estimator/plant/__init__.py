"""The plant: heating schedules, the actuator, the twin and its capture model, controllers."""
