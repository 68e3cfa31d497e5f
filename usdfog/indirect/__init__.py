"""Indirect light: multiple scattering in the fog and the light that surfaces and fog pass each other.

See transport.py for the model and what it leaves out; grid.py, kernels.py and surfels.py for its
discretisation.
"""
