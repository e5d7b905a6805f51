"""cade shield package."""
