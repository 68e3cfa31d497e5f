"""Farm recipes for usdfog batch fits (README.md here): farm.py, the commands that start a Dask
scheduler and its workers; shot.py, one manifest shot as one command, for managers that run a command
per task (OpenCue, Deadline). Both go through usdfog's Python API."""
