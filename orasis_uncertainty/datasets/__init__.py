"""Readers of public data sets (MRCLAM)."""
