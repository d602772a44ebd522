"""The robot model: its description, kinematics (eqs 1-6) and simplified dynamics (eqs 7-18)."""
