"""SinuSim server package."""
