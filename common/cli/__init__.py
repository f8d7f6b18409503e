"""Command-line plumbing shared by the node apps (typer)."""
