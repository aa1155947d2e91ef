"""Plants and models: the RR arm, serial chains from URDF, payloads, the GP model and
the shipped robots.  Imports only :mod:`arfbl_jax.core`."""
