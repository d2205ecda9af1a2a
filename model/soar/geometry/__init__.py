"""Preprocessing shared by training, evaluation and serving: numpy only, never torch."""
