"""Simulation: the closed loop (continuous or sampled), :func:`~arfbl_jax.simulate`,
its solution and metrics.  Imports controllers, plants and the core."""
