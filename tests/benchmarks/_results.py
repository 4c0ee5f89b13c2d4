"""Shared between the benchmark module and its conftest (one module object for both)."""

RESULTS: dict[str, dict] = {}
