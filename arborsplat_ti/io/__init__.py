"""Outputs others open: recordings for the rerun viewer and Foxglove (MCAP)."""
