"""Environments with the point-cloud observation {point_cloud (P, 6) xyz+rgb, agent_pos (D,)}."""
