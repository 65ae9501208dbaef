"""The marimo apps: the guided session (session.py) and the review (review.py)."""
