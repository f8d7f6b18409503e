"""Command-line plumbing shared by the apps (typer).

- ``options``: node commands generated from a node's pydantic settings (flags, variables, help).
- ``meta``: the CLI metadata a settings field carries (help panel, flag aliases); no typer import.
- ``files``: output paths checked up front; one-line failures.
- ``node``: building a node with one-line start-up errors, the exit summary, ``status``.
"""
