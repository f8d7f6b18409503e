"""bevsplit: the console-script glue that mounts the node apps and the offline tools."""

__version__ = "0.1.0"
