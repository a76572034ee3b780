"""Command-line experiments: one module per table, figure or study (``python -m experiments.NAME``)."""
