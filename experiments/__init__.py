"""Command-line entry points: `python -m experiments.train` (and later `experiments.run`)."""
