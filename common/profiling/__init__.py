"""The profiler: runs the pipelines per configuration and writes a measured profile."""
