"""The bottom layer: numerics (sums, solves, the smooth norm), file utilities, and the
reference trajectories, which every layer above reads (the GP's training data and RFBL's
bounds are computed along a reference, as is every closed loop)."""
