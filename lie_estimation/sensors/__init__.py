"""Measurement models behind one LandmarkModel protocol, registered by name, and the landmark map."""
