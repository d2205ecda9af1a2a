"""Pose solving from predicted scene coordinates, and its confidence: numpy only, never torch."""
