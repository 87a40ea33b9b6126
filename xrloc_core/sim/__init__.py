"""Simulation of the room: trajectories, the paper's measurement noise, and (in later modules)
clocks, collisions and the MAC. Everything is seeded through explicit ``numpy.random.Generator``s."""
