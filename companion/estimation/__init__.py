"""Estimators: the MLNN Luenberger observer, its single-layer baseline, fallback and health."""
