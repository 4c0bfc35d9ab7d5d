"""SinuSim bench package."""
