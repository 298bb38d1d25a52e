"""Simulation layer: the process (true robot and camera), references, scenarios and the
closed loop."""
