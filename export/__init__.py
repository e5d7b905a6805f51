"""cade export package."""
