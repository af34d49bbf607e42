"""ROS-free formats: the bag schema, message codecs, PointCloud2 field sets, bag reading and writing, safe file output.

Importing the package registers the built-in landmark field sets (:mod:`lie_estimation.io.clouds`): ``stereo`` and
``polar`` here, in the order clouds are tested for them, ``cartesian`` (the default) in ``clouds`` itself.
"""

from . import stereo_clouds  # noqa: F401  (registers the stereo field set; tried before polar, as the readers did)
from . import polar_clouds  # noqa: F401  (registers the polar field set)
