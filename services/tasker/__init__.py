"""The Robust Logical-Dynamical System executive: at 10 Hz, runs the highest-priority operator whose preconditions hold."""
