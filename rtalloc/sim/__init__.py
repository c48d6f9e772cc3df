"""Simulation: the plant, the PID loops, trajectories, the closed loop, the method registry,
scenarios, metrics, figures and run outputs."""
