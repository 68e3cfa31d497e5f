"""Batch fits over many shots, through usdfog's Python API (not the CLI in a subprocess)."""
