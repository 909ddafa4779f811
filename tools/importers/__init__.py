"""Importers of other tools' recordings into the log contract (``fieldroll import``)."""

MAX_GYRO_LAG_SAMPLES = 10
"""The largest gyro re-alignment of the BROAD importer (``gyro_lag_samples``; the measured lag is 1.25 samples)."""
