"""cade sim package."""
