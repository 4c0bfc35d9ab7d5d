"""SinuSim web package."""
