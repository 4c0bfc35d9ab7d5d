"""SinuSim controller package."""
