"""Synthetic UAV LiDAR benchmark (scenes, simulator, flights) and readers of real recordings."""
