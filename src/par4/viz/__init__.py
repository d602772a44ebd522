"""Pictures of the robot and of runs."""
