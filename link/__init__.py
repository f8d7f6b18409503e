"""The link node."""
