"""Pipelines over whole bags: replay, smoothing a bag, simulation, the dataset study runner."""
