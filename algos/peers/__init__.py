"""The libraries our agents are checked against: Stable-Baselines3 (and SBX, its JAX port).
A leaf: it takes what it needs (a builder, a class name) as arguments and imports no algorithm."""
