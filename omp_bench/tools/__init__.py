"""Inspection tools: the expert success report and a point cloud shown beside its camera image."""
