"""Benchmark implementations behind ``bevsplit bench``; each has a ``run(json_out=...)``."""
