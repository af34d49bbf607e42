"""Importers and measurement models for public robot datasets (UTIAS Lost in the Woods, UTIAS stereo dataset3).

Submodules are imported on demand (scipy and rosbags are needed only by the importers):
``polar`` (range-bearing(-elevation) landmark models), ``cloud`` (the polar PointCloud2 field sets),
``utias2d`` and ``utias_stereo`` (importers), ``evaluate`` (the ESKF runner with the polar model).
See ``docs/datasets.md``.
"""
