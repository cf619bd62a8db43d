"""pipeline: read robot logs, align and resample them, and build 20-step window datasets."""
