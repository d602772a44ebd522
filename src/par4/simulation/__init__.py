"""Closed-loop simulation: the scenario, the loop, the compiled engine and the results."""
