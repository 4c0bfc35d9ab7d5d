"""SinuSim devices package."""
