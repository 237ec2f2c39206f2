"""Data, training and evaluation of the learned backends (needs the ``train`` extra: torch)."""
