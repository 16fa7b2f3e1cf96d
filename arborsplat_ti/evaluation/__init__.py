"""Evaluation: trajectory error, image quality, semantic IoU of labels, renders and point clouds."""
