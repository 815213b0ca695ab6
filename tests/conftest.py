"""Shared test setup: small sizes, CPU-friendly XLA settings."""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
