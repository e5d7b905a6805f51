"""cade runtime: torch-free deployment of a CADE model bundle."""
