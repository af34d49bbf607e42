"""Evaluation of one run: trajectories, metrics (ATE, RPE, NEES), plots."""
