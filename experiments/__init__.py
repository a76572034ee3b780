"""Command-line experiments: one module per table, figure or study.

Run each as ``python -m experiments.NAME`` from the repository root.
"""
