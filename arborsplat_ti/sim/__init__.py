"""Synthetic orchard generator with full ground truth (docs/dataset.md, "Simulated orchard generator").

Entry point: `arborsplat_ti.sim.generate.generate` (command line: tools/make_orchard.py); the small
default demo sequence is `presets.DEMO`, generated on demand by `generate.ensure_demo`.
"""
