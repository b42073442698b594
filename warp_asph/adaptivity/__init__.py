"""Spatial adaptivity: particle splitting, merging and redistribution."""
