"""Numerical checks of the PBRS paper's claims: ``bench verify cql-brs`` and ``bench verify theorem1``."""
