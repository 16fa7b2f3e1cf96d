"""Shared pytest setup."""
import os

# torch's OpenMP workers spin after each parallel op by default, stealing the CPU from Taichi's
# threads on small machines (tests ran 2.5x slower on 2 busy cores); must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
