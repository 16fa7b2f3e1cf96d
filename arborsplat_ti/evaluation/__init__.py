"""Evaluation: trajectory error (trajectory.py); image and semantic metrics live beside it."""
