"""Controllers: the open :class:`~arfbl_jax.AbstractController` interface, eq. 14's
family (FBL, RFBL, ARFBL, sliding mode, the GP-variance term), Slotine-Li, RFBL's
bounds and the registry that names them.  Imports the plants and the core."""
