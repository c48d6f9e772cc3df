"""Real time: the fixed-rate loop and the closed loop flown against the wall clock."""
