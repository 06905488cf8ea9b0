"""Actors: CPU processes stepping batches of environments with the latest policy."""
