"""The orchard inventory of a run: trees, posts and fruit from the semantic cloud and the map.

Layer: above mapping and fusion (it reads their files), below evaluation (which scores it).
"""
from .build import LabelledPoints, build_inventory
from .config import InventoryConfig
from .run_folder import INVENTORY_DIR, read_run_inventory, run_inventory

__all__ = ["INVENTORY_DIR", "InventoryConfig", "LabelledPoints", "build_inventory", "read_run_inventory",
           "run_inventory"]
