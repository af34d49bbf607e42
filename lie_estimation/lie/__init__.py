"""The Lie groups and their algebra (numpy only): SO(2), SE(2), SO(3), SE(3), R^n, bundles, Jacobians, covariances."""
