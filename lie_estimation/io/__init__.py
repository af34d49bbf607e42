"""ROS-free formats: the bag schema, message codecs, PointCloud2 field sets, bag reading and writing, safe file output."""
