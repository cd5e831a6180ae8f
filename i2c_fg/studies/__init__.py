"""Reproducible studies (run by ``i2c-fg study NAME``; they write figures and tables)."""
