"""Evaluation: the mesh metrics (one definition each) and the labels-only oracle."""
