"""Reports: terminal tables and matplotlib figures of evaluations, profiles and runs."""
