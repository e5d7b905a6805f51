"""cade server package."""
